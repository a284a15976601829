"""End-to-end protection: CRC-8 SAE J1850, CRC-16/CCITT-FALSE and the rolling-counter check.

The CAN frames follow AUTOSAR E2E profile 1 in spirit: byte 0 is a CRC-8 (SAE J1850: poly
0x1D, init 0xFF, xorout 0xFF) over the 16-bit data ID (low byte first) and payload bytes 1..7;
the low nibble of byte 1 is a 4-bit rolling counter. The serial framing adds a CRC-16 over the
whole (id, data) record.
"""

from __future__ import annotations

import binascii


def _crc8_table(poly: int) -> bytes:
    table = bytearray(256)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table[i] = c
    return bytes(table)


_J1850 = _crc8_table(0x1D)


def crc8(data: bytes, init: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (check value of b'123456789' is 0x4B)."""
    table = _J1850
    c = init
    for b in data:
        c = table[c ^ b]
    return c ^ 0xFF


def crc8_e2e(data_id: int, data: bytes) -> int:
    """The CRC of a CAN frame: over the data ID (low, high byte) then data[1:] (byte 0 is the CRC)."""
    table = _J1850
    c = table[0xFF ^ (data_id & 0xFF)]
    c = table[c ^ ((data_id >> 8) & 0xFF)]
    for i in range(1, len(data)):
        c = table[c ^ data[i]]
    return c ^ 0xFF


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection; check 0x29B1), in C."""
    return binascii.crc_hqx(data, 0xFFFF)


# Verdicts of CounterCheck.check(); a value >= 0 means accepted with that many frames lost before it.
REPEATED = -1
OUT_OF_ORDER = -2


class CounterCheck:
    """Classifies each received rolling counter of one message stream (one ID, one direction).

    delta = (counter - last) mod 2**bits: 1 is ok, 0 a repeat (rejected), 2..max_delta means
    delta-1 frames were lost (accepted), anything above max_delta is an older frame arriving
    late (out of order, rejected). After a gap longer than the counter can tell (bus silence,
    a reboot), the stream would look out of order forever; so a frame that follows on from the
    previously rejected one resynchronises the check (counted as 'resync', its loss unknown).
    """

    __slots__ = ("bits", "modulo", "max_delta", "last", "rejected", "resynced", "counts")

    def __init__(self, bits: int = 4, max_delta: int | None = None) -> None:
        self.bits = bits
        self.modulo = 1 << bits
        # With 4 bits: up to 11 lost frames are still recognised as a loss, and a frame up to
        # 3 counts older than the last is recognised as late.
        self.max_delta = self.modulo - 4 if max_delta is None else max_delta
        if not 1 <= self.max_delta < self.modulo:
            raise ValueError(f"max_delta must be in 1..{self.modulo - 1}, got {self.max_delta}")
        self.last: int | None = None
        self.rejected: int | None = None
        self.resynced = False  # whether the last accepted counter was a resynchronisation
        self.counts = {"ok": 0, "repeated": 0, "out_of_order": 0, "lost": 0, "resync": 0}

    def reset(self) -> None:
        """Forget the stream (the next counter is accepted as the first)."""
        self.last = None
        self.rejected = None

    def check(self, counter: int) -> int:
        """Classify ``counter``: lost-frame count (>= 0, accepted), REPEATED or OUT_OF_ORDER."""
        counts = self.counts
        last = self.last
        self.resynced = False
        if last is None:
            self.last = counter
            counts["ok"] += 1
            return 0
        delta = (counter - last) % self.modulo
        if delta == 1:
            self.last = counter
            self.rejected = None
            counts["ok"] += 1
            return 0
        if delta == 0:
            counts["repeated"] += 1
            return REPEATED
        if delta <= self.max_delta:
            self.last = counter
            self.rejected = None
            counts["ok"] += 1
            counts["lost"] += delta - 1
            return delta - 1
        if self.rejected is not None and (counter - self.rejected) % self.modulo == 1:
            self.last = counter
            self.rejected = None
            self.resynced = True
            counts["resync"] += 1
            return delta - 1
        self.rejected = counter
        counts["out_of_order"] += 1
        return OUT_OF_ORDER
