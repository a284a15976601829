"""End-to-end protection of every frame: CRC with the data ID, freshness, optional MAC.

The header of every frame (hal.protocol.can_codec has the layout, pneuservo.dbc the same):

    bytes 0..3    CRC-32 (IEEE 802.3, zlib's) over the data ID (4 bytes, little endian) and
                  bytes 4..end, so a frame is bound to its message, node and base (AUTOSAR
                  E2E profile 4 style; the data ID is the arbitration ID and is not sent twice)
    bytes 4..7    Counter: the sender's 32-bit freshness value, one per sender across all its
                  messages, +1 per frame, from a random start each session (so a capture
                  from another session lands outside the window)
    bytes 8..11   Timestamp: the sender's clock at sending [us, modulo 2**32]
    ...           the message's signals
    last 8 bytes  MAC: HMAC-SHA256 truncated to 64 bits over the data ID and bytes 4 up to the MAC
                  (data ID, freshness, timestamp, signals: SecOC's authenticator), or zero
                  without a key

``Freshness`` is the receiver's check of one sender's stream: a frame is accepted only if
its counter is strictly newer than the last accepted one and at most ``window`` ahead, and
its timestamp is at most ``max_age`` behind the sender's clock as this receiver has mapped
it (the smallest transit seen, allowed to drift). A stream starts, and restarts after
``resync_time`` without an accepted frame (a reboot, a restart of the sender), on
``resync_frames`` frames that follow each other with advancing timestamps.

CRC-16/CCITT-FALSE is the serial framing's own check over each record.
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
import os
import stat

MASK32 = 0xFFFFFFFF
HALF32 = 1 << 31
_WRAP = float(1 << 32)
MAC_BYTES = 8

# Verdicts of Freshness.check(); a value >= 0 means accepted with that many frames lost before it.
REPLAY = -1  # not newer than the last accepted counter: a repeat, a late or a replayed frame
GAP = -2  # further ahead than the window: not a loss the receiver can explain (forged, or a restart)
STALE = -3  # newer counter but older than max_age by the sender's clock
UNSYNCED = -4  # the stream is (re)starting: waiting for resync_frames consecutive frames


def crc_init(data_id: int) -> int:
    """The CRC-32 state after the data ID: a frame's CRC is binascii.crc32(frame[4:], this)."""
    return binascii.crc32((data_id & MASK32).to_bytes(4, "little"))


def crc32_e2e(data_id: int, frame: bytes) -> int:
    """The CRC of a frame: over the data ID (4 bytes, little endian), then frame[4:]."""
    return binascii.crc32(memoryview(frame)[4:], crc_init(data_id))


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection; check 0x29B1), in C."""
    return binascii.crc_hqx(data, 0xFFFF)


def mac(key: bytes, data_id: int, body: bytes) -> bytes:
    """The truncated HMAC-SHA256 authenticator of ``body`` (the frame from byte 4 up to the MAC)."""
    return hmac.digest(key, (data_id & MASK32).to_bytes(4, "little") + body, hashlib.sha256)[:MAC_BYTES]


class KeyFileError(ValueError):
    """The key file cannot be used (the message names the file and the reason)."""


def load_key(path: str) -> bytes:
    """The shared key from ``path``: hex text (32..128 hex digits), refused if others may read it."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as exc:
        raise KeyFileError(f"rig.e2e.key_file {path!r}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"rig.e2e.key_file {path!r}: not a regular file")
        if st.st_mode & (stat.S_IROTH | stat.S_IWOTH | stat.S_IWGRP):
            raise KeyFileError(f"rig.e2e.key_file {path!r}: mode {stat.S_IMODE(st.st_mode):04o} lets others read "
                            "or write it (chmod 0600 or 0640)")
        text = os.read(fd, 4096).decode("ascii", "replace").strip()
    finally:
        os.close(fd)
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyFileError(f"rig.e2e.key_file {path!r}: not hex text") from None
    if not 16 <= len(key) <= 64:
        raise KeyFileError(f"rig.e2e.key_file {path!r}: {len(key)} bytes; the key must have 16..64 bytes")
    return key


class Freshness:
    """The receiver's freshness check of one sender's frames (see the module docstring).

    ``check(counter, timestamp, now)``: counter and timestamp [us] as sent, ``now`` this
    receiver's clock [s]. Returns the number of frames lost before this one (>= 0, accepted)
    or REPLAY, GAP, STALE or UNSYNCED (refused; nothing changes but the resync candidate).
    """

    __slots__ = ("window", "max_age_us", "resync_time", "resync_frames", "drift", "last", "last_ts",
                 "base", "t_accept", "cand", "cand_ts", "cand_n", "cand_base", "resynced", "syncs")

    def __init__(self, window: int = 1000, max_age: float = 0.1, resync_time: float = 0.5,
                 resync_frames: int = 1, drift: float = 2e-4) -> None:
        if not 1 <= window < HALF32:
            raise ValueError(f"window must be in 1..2**31-1, got {window}")
        self.window = window
        self.max_age_us = max_age * 1e6
        self.resync_time = resync_time
        self.resync_frames = max(1, resync_frames)
        self.drift = drift  # the sender's clock may run this much slower than ours [s/s]
        self.syncs = 0  # how often the stream (re)started
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next resync_frames consecutive frames start it again."""
        self.last: int | None = None
        self.last_ts = 0
        self.base = 0.0  # smallest (receive time - timestamp) seen [us, modulo 2**32]
        self.t_accept = 0.0
        self.cand: int | None = None
        self.cand_ts = 0
        self.cand_n = 0
        self.cand_base = 0.0
        self.resynced = False

    def check(self, counter: int, timestamp: int, now: float) -> int:
        self.resynced = False
        now_us = int(now * 1e6)
        off = (now_us - timestamp) & MASK32
        last = self.last
        if last is not None and now - self.t_accept > self.resync_time:
            self.reset()  # nothing accepted for a while: the sender may have restarted
            last = None
        if last is None:
            return self._candidate(counter, timestamp, off, now)
        d = (counter - last) & MASK32
        if d == 0 or d >= HALF32:
            return REPLAY
        if d > self.window:
            return GAP
        age = (off - self.base) % _WRAP  # float: the drift allowance is a fraction of a us per frame
        if age >= HALF32:  # faster than any frame before: the new smallest transit
            self.base = off
        elif age > self.max_age_us:
            return STALE
        else:  # let the mapping follow a sender clock that runs slow
            self.base = (self.base + min(age, self.drift * (now - self.t_accept) * 1e6)) % _WRAP
        self.last, self.last_ts, self.t_accept = counter, timestamp, now
        return d - 1

    def _candidate(self, counter: int, timestamp: int, off: int, now: float) -> int:
        if (self.cand is not None and (counter - self.cand) & MASK32 == 1
                and 0 < (timestamp - self.cand_ts) & MASK32 < HALF32):
            self.cand_n += 1
            if (off - self.cand_base) % _WRAP >= HALF32:
                self.cand_base = off
        else:
            self.cand_n = 1
            self.cand_base = off
        self.cand, self.cand_ts = counter, timestamp
        if self.cand_n < self.resync_frames:
            return UNSYNCED
        self.last, self.last_ts, self.t_accept, self.base = counter, timestamp, now, self.cand_base
        self.cand = None
        self.resynced = True
        self.syncs += 1
        return 0
