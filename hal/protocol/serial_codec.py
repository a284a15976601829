"""The serial protocol: the CAN codec's frames on a byte stream, COBS-framed with a CRC-16.

On the wire, each frame is ``0x00 | COBS(record) | 0x00`` with
``record = arbitration ID (2 bytes, little endian) | the 32 CAN FD data bytes | CRC-16/CCITT-FALSE
of the first 34 bytes (2 bytes, big endian)``. COBS removes every 0x00 from the record, so 0x00
only ever delimits; the leading delimiter ends any garbage before the frame, so a frame that
follows line noise is still decoded. The messages inside, with their freshness, CRC-32, MAC and range
checks, are exactly the CAN codec's: this module only adds the framing.

Bandwidth: 39 bytes per frame, so a 1 kHz stream each way needs at least 390 kbit/s
(460800 baud or faster, with 10 bits per byte; the default is 1 Mbaud).
"""

from __future__ import annotations

from typing import Any

from hal.messages import Message
from hal.protocol.can_codec import DBC_BASE_ID, FRAME_LENGTH, CanCodec, Role
from hal.protocol.e2e import crc16

RECORD_LENGTH = 2 + FRAME_LENGTH + 2
_MAX_ENCODED = RECORD_LENGTH + 1  # COBS adds one byte per 254


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the result has no 0x00 (not delimited here)."""
    out = bytearray()
    for part in data.split(b"\0"):
        while len(part) >= 254:
            out.append(0xFF)
            out += part[:254]
            part = part[254:]
        out.append(len(part) + 1)
        out += part
    return bytes(out)


def cobs_decode(enc: bytes) -> bytes | None:
    """Inverse of cobs_encode; None if ``enc`` is not a valid COBS block."""
    if 0 in enc:
        return None
    out = bytearray()
    i, n = 0, len(enc)
    while i < n:
        code = enc[i]
        j = i + code
        if code == 0 or j > n:
            return None
        out += enc[i + 1 : j]
        i = j
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def frame(arbitration_id: int, data: bytes) -> bytes:
    """One delimited serial frame for a CAN (id, data) pair."""
    record = arbitration_id.to_bytes(2, "little") + data
    return b"\0" + cobs_encode(record + crc16(record).to_bytes(2, "big")) + b"\0"


class StreamDecoder:
    """Turns received bytes, in chunks of any size, into checked messages.

    Never raises on input: a chunk between delimiters that is not a valid frame is dropped
    and counted (``bad_frames``, its bytes in ``garbage_bytes``; ``bad_crc16`` when only the
    CRC failed); then the CAN codec's checks apply to the frame inside.
    """

    def __init__(self, can: CanCodec) -> None:
        self.can = can
        self._buf = b""
        self.stats: dict[str, int] = {"frames": 0, "bad_frames": 0, "bad_crc16": 0, "garbage_bytes": 0}

    def feed(self, data: bytes) -> list[Message]:
        parts = (self._buf + data).split(b"\0")
        self._buf = parts.pop()
        if len(self._buf) > _MAX_ENCODED:  # no delimiter in sight: cannot be a frame, do not grow
            self._reject(self._buf)
            self._buf = b""
        out: list[Message] = []
        for chunk in parts:
            if chunk:
                msg = self._frame(chunk)
                if msg is not None:
                    out.append(msg)
        return out

    def _reject(self, chunk: bytes) -> None:
        self.stats["bad_frames"] += 1
        self.stats["garbage_bytes"] += len(chunk)

    def _frame(self, chunk: bytes) -> Message | None:
        record = cobs_decode(chunk) if len(chunk) <= _MAX_ENCODED else None
        if record is None or len(record) != RECORD_LENGTH:
            self._reject(chunk)
            return None
        if crc16(record[:-2]) != int.from_bytes(record[-2:], "big"):
            self.stats["bad_crc16"] += 1
            self._reject(chunk)
            return None
        self.stats["frames"] += 1
        return self.can.decode(int.from_bytes(record[:2], "little"), record[2:-2])


class SerialCodec:
    """Encoder and stream decoder of one side of a serial link (see CanCodec for role)."""

    def __init__(self, base_id: int = DBC_BASE_ID, node_id: int = 0, role: Role | None = None,
                 **e2e: Any) -> None:
        self.can = CanCodec(base_id, node_id, role, **e2e)  # e2e, key, clock: see CanCodec
        self.stream = StreamDecoder(self.can)

    def encode(self, msg: Message, *, strict: bool = True) -> bytes:
        return frame(*self.can.encode(msg, strict=strict))

    def feed(self, data: bytes) -> list[Message]:
        return self.stream.feed(data)

    receive = feed  # the Link adapter: a chunk of bytes -> messages

    @property
    def stats(self) -> dict[str, int]:
        return {**self.can.stats, **self.stream.stats}
