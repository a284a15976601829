"""The CAN protocol: hal.messages <-> (arbitration ID, 32 data bytes), as defined by pneuservo.dbc.

The DBC (loaded once with cantools) is the definition. cantools alone is slow (about 6 us to
encode a command) and checks neither E2E fields nor limits, so the codec compiles each
message's signals (start bit, length, scale, offset, limits) into shift-and-mask layouts over
one little-endian integer and does the whole job (CRC, freshness, MAC, range, dataclass)
itself (benchmarks/hal_cost.py). Tests cross-check that cantools and the layouts agree bit
for bit.

Frames are CAN FD, 32 bytes: the E2E header of hal.protocol.e2e (CRC-32 with the data ID,
the sender's 32-bit freshness counter, its timestamp), up to 12 bytes of signals, and an
8-byte MAC (zero without a key). Classic CAN's 8 bytes cannot hold this: the 1 kHz sensor
frame alone fills them.

IDs: the DBC holds the IDs for base_id 0x100 and node_id 0. On the bus,
``arbitration ID = base_id + (DBC ID - 0x100) + node_id``: each message has a block of 16
IDs (its offset * 16), one per node. The E2E data ID is the arbitration ID itself, so a
frame is bound to its message, node and base.

SensorFrame and CommandFrame carry their sequence number in full (Seq, 32 bits), so a gap in
seq is exactly the frames of that message lost; the header's counter is the sender's across
all its messages and only says that the frame is fresh.
"""

from __future__ import annotations

import binascii
import functools
import hmac
import secrets
import time
import importlib.resources
import math
import struct
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Literal

import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from cantools.database.can.signal import Signal

from hal.messages import (
    CommandFrame,
    DspConfig,
    DspState,
    DspStatus,
    Fault,
    Heartbeat,
    Inject,
    InjectKind,
    Message,
    SensorFrame,
    STATUS,
    VALVES,
    Valve,
)
from hal.protocol.e2e import GAP, MAC_BYTES, MASK32, REPLAY, STALE, Freshness, crc_init, mac

if TYPE_CHECKING:
    from hal.config import E2EConfig

DBC_BASE_ID = 0x100
FRAME_LENGTH = 32
HEADER = ("CRC", "Counter", "Timestamp", "MAC")  # the E2E fields, the codec's own
_MAC_AT = FRAME_LENGTH - MAC_BYTES
_MAC_SHIFT = _MAC_AT * 8
_F32 = struct.Struct("<f")
_F32_MAX = 3.4028234663852886e38


@functools.cache
def load_db() -> Database:
    """The shipped DBC, parsed once per process."""
    path = importlib.resources.files("pneuservo") / "data" / "pneuservo.dbc"
    return cantools.database.load_string(path.read_text(), database_format="dbc")


class _Field:
    """One DBC signal compiled to a shift and mask over the frame as a little-endian int."""

    __slots__ = ("name", "shift", "mask", "scale", "offset", "signed", "is_float", "is_int", "lo", "hi", "wlo", "whi")

    def __init__(self, s: Signal) -> None:
        if s.byte_order != "little_endian":
            raise ValueError(f"signal {s.name}: only Intel byte order is compiled")
        self.name = s.name
        self.shift, self.mask = s.start, (1 << s.length) - 1
        self.scale, self.offset = float(s.scale), float(s.offset)
        self.signed, self.is_float = s.is_signed, s.is_float
        self.is_int = s.scale == 1 and s.offset == 0 and not s.is_float
        lo = -math.inf if s.minimum is None else s.minimum
        hi = math.inf if s.maximum is None else s.maximum
        if self.is_float:
            self.lo, self.hi = float(lo), float(hi)
            return
        # Wire range of the raw code, and the valid range (DBC min/max) as raw codes.
        self.wlo, self.whi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, self.mask)
        self.lo = max(self.wlo, math.ceil((lo - self.offset) / self.scale - 1e-6)) if lo > -math.inf else self.wlo
        self.hi = min(self.whi, math.floor((hi - self.offset) / self.scale + 1e-6)) if hi < math.inf else self.whi

    def pack(self, value: float, strict: bool) -> int:
        if self.is_float:
            if strict and not self.lo <= value <= self.hi:
                raise ValueError(f"{self.name}={value} outside [{self.lo}, {self.hi}]")
            if abs(value) > _F32_MAX and value == value:
                value = math.copysign(math.inf, value)
            return int.from_bytes(_F32.pack(value), "little") << self.shift
        if value != value:
            raise ValueError(f"{self.name} is NaN")
        if math.isinf(value):
            if strict:
                raise ValueError(f"{self.name}={value}")
            value = math.copysign(1e300, value)  # saturates below
        r = round((value - self.offset) / self.scale)
        if not self.lo <= r <= self.hi:
            if strict:
                lo, hi = self.lo * self.scale + self.offset, self.hi * self.scale + self.offset
                raise ValueError(f"{self.name}={value} outside [{lo:g}, {hi:g}]")
            r = min(max(r, self.wlo), self.whi)  # saturate like an ADC: sends out-of-range codes on purpose
        return (r & self.mask) << self.shift

    def unpack(self, raw: int) -> tuple[Any, bool]:
        """(physical value, whether it is inside the DBC range) from the whole frame's int."""
        r = (raw >> self.shift) & self.mask
        if self.is_float:
            v = _F32.unpack(r.to_bytes(4, "little"))[0]
            return v, self.lo <= v <= self.hi
        if self.signed and r > self.whi:
            r -= self.mask + 1
        return (r if self.is_int else r * self.scale + self.offset), self.lo <= r <= self.hi


class Layout:
    """The signals of one message (one multiplexer value), packed and unpacked in a fixed order."""

    def __init__(self, signals: Sequence[Signal]) -> None:
        self.fields = tuple(_Field(s) for s in signals)
        self._plain = tuple(
            (f.shift, f.mask, f.scale, f.offset, f.lo, f.hi, f.is_int)
            for f in self.fields
            if not f.is_float and not f.signed
        )
        self._fast = len(self._plain) == len(self.fields)

    def pack(self, values: Sequence[float], strict: bool = True) -> int:
        if strict and self._fast:  # the command frame: unsigned scaled integers, every cycle
            try:
                raw = 0
                for (shift, mask, scale, offset, lo, hi, _), v in zip(self._plain, values):
                    r = round((v - offset) / scale)
                    if r < lo or r > hi:
                        break
                    raw |= r << shift
                else:
                    return raw
            except (ValueError, OverflowError, TypeError):  # NaN, inf, not a number
                pass
        return self.pack_fields(values, strict)  # which names the field that is out of range

    def pack_fields(self, values: Sequence[float], strict: bool = True) -> int:
        """``pack`` field by field, each with its own checks and message (and saturation)."""
        raw = 0
        for f, v in zip(self.fields, values):
            raw |= f.pack(v, strict)
        return raw

    def unpack(self, raw: int) -> list[Any] | None:
        """Physical values in order, or None if one is outside its DBC range."""
        out: list[Any] = []
        if self._fast:  # the hot frames: unsigned scaled integers only
            for shift, mask, scale, offset, lo, hi, is_int in self._plain:
                r = (raw >> shift) & mask
                if r < lo or r > hi:
                    return None
                out.append(r if is_int else r * scale + offset)
            return out
        for f in self.fields:
            v, ok = f.unpack(raw)
            if not ok:
                return None
            out.append(v)
        return out


# How each dataclass maps onto its DBC signals (the HEADER fields are the codec's own).
ToValues = Callable[[Any], tuple]
FromValues = Callable[[list], Message]
_HB = ("State", "Node", "Uptime")
_MAPS: dict[str, tuple[tuple[str, ...], ToValues, FromValues]] = {
    "SensorFrame": (
        ("Seq", "Status", "Position", "P1", "P2"),
        lambda m: (m.seq & MASK32, int(m.status), m.x, m.p1, m.p2),
        lambda v: SensorFrame(v[0], v[2], v[3], v[4], STATUS[v[1]]),
    ),
    "CommandFrame": (
        ("Seq", "Valve", "Enable", "Voltage"),
        lambda m: (m.seq & MASK32, int(m.valve), 1 if m.enable else 0, m.voltage),
        lambda v: CommandFrame(v[0], v[3], VALVES[v[1]], v[2] == 1),
    ),
    "HeartbeatPc": (_HB, lambda m: (int(m.state), m.node, m.uptime), lambda v: Heartbeat(v[1], DspState(v[0]), v[2])),
    "HeartbeatDsp": (_HB, lambda m: (int(m.state), m.node, m.uptime), lambda v: Heartbeat(v[1], DspState(v[0]), v[2])),
    "DspStatus": (
        ("State", "Flags", "FaultCode", "RxOk", "RxBad", "WatchdogTrips"),
        lambda m: (int(m.state), int(m.flags), m.fault_code, m.rx_ok & MASK32, m.rx_bad & 0xFFFF, m.watchdog_trips & 0xFF),
        lambda v: DspStatus(DspState(v[0]), STATUS[v[1]], v[3], v[4], v[5], v[2]),
    ),
    "Fault": (("Code", "Value"), lambda m: (m.code, m.value), lambda v: Fault(v[0], v[1])),
    "DspConfig": (
        ("SafeValve", "ResetFault", "WatchdogTimeout"),
        lambda m: (int(m.safe_valve), 1 if m.reset_fault else 0, m.watchdog_timeout),
        lambda v: DspConfig(v[2], Valve(v[0]), bool(v[1])),
    ),
    # Inject is multiplexed on Kind: a float32 magnitude for kinds 0..9, amplitude + frequency for SINE.
    "Inject": (
        ("Kind", "Magnitude", "Duration"),
        lambda m: (int(m.kind), m.magnitude, m.duration),
        lambda v: Inject(InjectKind(v[0]), v[1], v[2]),
    ),
    "Inject/SINE": (
        ("Kind", "Amplitude", "Frequency", "Duration"),
        lambda m: (int(m.kind), m.magnitude, m.frequency, m.duration),
        lambda v: Inject(InjectKind(v[0]), v[1], v[3], v[2]),
    ),
}
_TYPES: dict[type, str] = {
    SensorFrame: "SensorFrame",
    CommandFrame: "CommandFrame",
    DspStatus: "DspStatus",
    Fault: "Fault",
    DspConfig: "DspConfig",
    Inject: "Inject",
}
DIRECTION = {  # who sends each DBC message (the DBC's transmitter, checked at load)
    "SensorFrame": "dsp", "HeartbeatDsp": "dsp", "DspStatus": "dsp", "Fault": "dsp",
    "CommandFrame": "pc", "HeartbeatPc": "pc", "DspConfig": "pc", "Inject": "pc",
}  # fmt: skip


class _Entry:
    """Codec state of one DBC message on this bus: its ID, CRC start and layouts."""

    __slots__ = ("name", "arb_id", "crc0", "sender", "mux", "layouts")

    def __init__(self, m: DbcMessage, arb_id: int) -> None:
        self.name = m.name
        self.arb_id = arb_id
        self.crc0 = crc_init(arb_id)
        self.sender = DIRECTION[m.name]
        mux = [s for s in m.signals if s.is_multiplexer]
        self.mux = _Field(mux[0]) if mux else None
        # layouts[mux value] = (Layout, to_values, from_values); key None when not multiplexed
        self.layouts: dict[int | None, tuple[Layout, ToValues, FromValues]] = {}
        by_name = {s.name: s for s in m.signals}
        keys: list[int | None] = [None] if self.mux is None else list(range(self.mux.lo, self.mux.hi + 1))
        for key in keys:
            map_name = m.name
            if key is not None and key == InjectKind.SINE:
                map_name = f"{m.name}/SINE"
            names, to_v, from_v = _MAPS[map_name]
            sigs = [by_name[n] for n in names]
            if key is not None and any(s.multiplexer_ids is not None and key not in s.multiplexer_ids for s in sigs):
                raise ValueError(f"{map_name}: signal map does not match the DBC multiplexing for {key}")
            self.layouts[key] = (Layout(sigs), to_v, from_v)



Role = Literal["pc", "dsp"]


_HEADER_BITS = {"CRC": (0, 32), "Counter": (32, 32), "Timestamp": (64, 32), "MAC": (_MAC_AT * 8, MAC_BYTES * 8)}
# Refusal reasons, as counted in stats: the E2E checks, then frames that are not ours or not well formed.
E2E_KEYS = ("crc", "mac", "replay", "gap", "stale")
MALFORMED_KEYS = ("unknown_id", "wrong_direction", "bad_length", "out_of_range")
_VERDICT = {REPLAY: "replay", GAP: "gap", STALE: "stale"}


class CanCodec:
    """Encodes and checks the protocol's frames for one bus (base_id, node_id) and one role.

    ``role`` ('pc' or 'dsp') picks which heartbeat message this side sends and restricts
    decoding to the other side's messages (own-direction frames are counted as
    'wrong_direction'). ``role=None`` decodes everything and sends the PC heartbeat: for
    tools and tests. ``e2e`` (hal.config.E2EConfig) sets the freshness window and ages;
    ``key`` turns the MAC on (both sides need the same); ``clock`` [s] stamps and ages frames.
    """

    STAT_KEYS = ("decoded", "encoded", *MALFORMED_KEYS, *E2E_KEYS, "unsynced", "lost", "resync")

    def __init__(self, base_id: int, node_id: int, role: Role | None = None, e2e: "E2EConfig | None" = None,
                 key: bytes | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        if role not in ("pc", "dsp", None):
            raise ValueError(f"role must be 'pc', 'dsp' or None, got {role!r}")
        db = load_db()
        self.base_id, self.node_id, self.role = base_id, node_id, role
        self.key = key or None
        self.clock = clock
        self.entries: dict[str, _Entry] = {}
        for m in db.messages:
            arb = base_id + (m.frame_id - DBC_BASE_ID) + node_id
            if not 0 <= arb <= 0x7FF:
                raise ValueError(f"base_id 0x{base_id:X} + node_id {node_id}: {m.name} gets ID 0x{arb:X}, beyond 11 bits")
            header = {s.name: (s.start, s.length) for s in m.signals if s.name in HEADER}
            if m.length != FRAME_LENGTH or [s.lower() for s in m.senders] != [DIRECTION[m.name]] \
                    or header != _HEADER_BITS:
                raise ValueError(f"pneuservo.dbc: {m.name} must be {FRAME_LENGTH} bytes sent by "
                                 f"{DIRECTION[m.name]} with the E2E header {_HEADER_BITS}")
            self.entries[m.name] = _Entry(m, arb)
        own = role or "pc"
        self._tx: dict[type, _Entry] = {t: self.entries[n] for t, n in _TYPES.items()}
        self._tx[Heartbeat] = self.entries["HeartbeatPc" if own == "pc" else "HeartbeatDsp"]
        self._rx: dict[int, _Entry] = {
            e.arb_id: e for e in self.entries.values() if role is None or DIRECTION[e.name] != role
        }
        self._own_ids = frozenset(e.arb_id for e in self.entries.values()) - self._rx.keys()
        # The freshness value: one per sender, from a random start (see hal.protocol.e2e).
        self.tx_counter = secrets.randbits(32)
        kw = {} if e2e is None else {"window": e2e.window, "max_age": e2e.max_age,
                                     "resync_time": e2e.resync_time, "resync_frames": e2e.resync_frames}
        self.fresh = {side: Freshness(**kw) for side in ("pc", "dsp") if side != role}
        self.stats: dict[str, int] = dict.fromkeys(self.STAT_KEYS, 0)

    def rx_ids(self) -> list[int]:
        """The arbitration IDs this side receives (for the bus's receive filters)."""
        return sorted(self._rx)

    def encode(self, msg: Message, *, strict: bool = True) -> tuple[int, bytes]:
        """(arbitration ID, 32 bytes) with counter, timestamp, MAC and CRC set.

        A value outside its DBC range raises ValueError; ``strict=False`` saturates to what
        the wire can carry instead, which may still be out of range (the emulated DSP's
        out-of-range injection uses this).
        """
        e = self._tx[type(msg)]
        layout, to_values, _ = e.layouts[None] if e.mux is None else e.layouts[int(msg.kind)]
        counter = self.tx_counter = (self.tx_counter + 1) & MASK32
        ts = int(self.clock() * 1e6) & MASK32
        raw = layout.pack(to_values(msg), strict) | counter << 32 | ts << 64
        body = raw.to_bytes(FRAME_LENGTH, "little")
        if self.key is not None:
            body = body[:_MAC_AT] + mac(self.key, e.arb_id, body[4:_MAC_AT])
        crc = binascii.crc32(memoryview(body)[4:], e.crc0)
        self.stats["encoded"] += 1
        return e.arb_id, crc.to_bytes(4, "little") + body[4:]

    def decode(self, arbitration_id: int, data: bytes) -> Message | None:
        """The message, or None with the reason counted in ``stats``. Never raises on bad input."""
        stats = self.stats
        e = self._rx.get(arbitration_id)
        if e is None:
            stats["wrong_direction" if arbitration_id in self._own_ids else "unknown_id"] += 1
            return None
        if len(data) != FRAME_LENGTH:
            stats["bad_length"] += 1
            return None
        raw = int.from_bytes(data, "little")  # the whole frame: the header's fields and the signals are shifts of it
        if raw & MASK32 != binascii.crc32(memoryview(data)[4:], e.crc0):
            stats["crc"] += 1
            return None
        if self.key is None:
            if raw >> _MAC_SHIFT:  # the sender has a key and we have none: say so rather than accept unchecked
                stats["mac"] += 1
                return None
        elif not hmac.compare_digest(bytes(data[_MAC_AT:]), mac(self.key, arbitration_id, bytes(data[4:_MAC_AT]))):
            stats["mac"] += 1
            return None
        fresh = self.fresh[e.sender]
        lost = fresh.check((raw >> 32) & MASK32, (raw >> 64) & MASK32, self.clock())
        if lost < 0:
            stats[_VERDICT.get(lost, "unsynced")] += 1
            return None
        stats["lost"] += lost
        if fresh.resynced:
            stats["resync"] += 1
        # The counter consumed this frame even if its values are bad: it is rejected, not lost.
        if e.mux is None:
            layout, _, from_values = e.layouts[None]
        else:
            sel = e.layouts.get((raw >> e.mux.shift) & e.mux.mask)
            if sel is None:
                stats["out_of_range"] += 1
                return None
            layout, _, from_values = sel
        values = layout.unpack(raw)
        if values is None:
            stats["out_of_range"] += 1
            return None
        stats["decoded"] += 1
        return from_values(values)

    def receive(self, unit: tuple[int, bytes]) -> list[Message]:
        """Link adapter: one (arbitration_id, data) frame -> [message] or []."""
        msg = self.decode(unit[0], unit[1])
        return [] if msg is None else [msg]

    def signal_values(self, arbitration_id: int, data: bytes) -> dict[str, Any] | None:
        """Physical signal values of a frame by the compiled layout, without any checks (tools, tests)."""
        e = next((e for e in self.entries.values() if e.arb_id == arbitration_id), None)
        if e is None or len(data) != FRAME_LENGTH:
            return None
        raw = int.from_bytes(data, "little")
        key = None if e.mux is None else (raw >> e.mux.shift) & e.mux.mask
        if key not in e.layouts:
            return None
        out: dict[str, Any] = {"CRC": raw & MASK32, "Counter": (raw >> 32) & MASK32,
                               "Timestamp": ((raw >> 64) & MASK32) * 1e-6, "MAC": raw >> (_MAC_AT * 8)}
        out.update((f.name, f.unpack(raw)[0]) for f in e.layouts[key][0].fields)
        return out

    def reset_counters(self) -> None:
        """Forget every receive stream (after a link reopen): they restart on consecutive frames."""
        for f in self.fresh.values():
            f.reset()


def refusals(stats: dict[str, int]) -> dict[str, int]:
    """A link's drop counters grouped by reason: the E2E checks, malformed frames, bus errors."""
    out = {k: stats.get(k, 0) for k in E2E_KEYS}
    out["malformed"] = sum(stats.get(k, 0) for k in (*MALFORMED_KEYS, "bad_frames", "malformed"))
    out["bus_error"] = stats.get("bus_errors", 0)
    return out
