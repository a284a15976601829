"""E2E primitives: the CRCs, the freshness check and the MAC key file."""

from __future__ import annotations

import binascii
import os

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.protocol.e2e import (GAP, MASK32, REPLAY, STALE, UNSYNCED, Freshness, KeyFileError, crc16, crc32_e2e,
                              load_key)


def crc16_bitwise(data: bytes) -> int:
    c = 0xFFFF
    for b in data:
        c ^= b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
    return c


def crc32_bitwise(data: bytes) -> int:
    """Reference CRC-32 (IEEE 802.3, reflected poly 0xEDB88320), bit by bit."""
    c = 0xFFFFFFFF
    for b in data:
        c ^= b
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
    return c ^ 0xFFFFFFFF


def test_check_values() -> None:
    assert crc16(b"123456789") == 0x29B1
    assert binascii.crc32(b"123456789") == 0xCBF43926


@given(st.binary(max_size=64))
def test_crc16_matches_bitwise_reference(data: bytes) -> None:
    assert crc16(data) == crc16_bitwise(data)


@given(st.integers(0, 0x7FF), st.binary(min_size=4, max_size=40))
def test_e2e_crc_covers_data_id_then_the_frame_after_the_crc(data_id: int, frame: bytes) -> None:
    assert crc32_e2e(data_id, frame) == crc32_bitwise(data_id.to_bytes(4, "little") + frame[4:])
    assert crc32_e2e(data_id, b"\0" * 4 + frame[4:]) == crc32_e2e(data_id, b"\xff" * 4 + frame[4:])


def fresh() -> Freshness:
    return Freshness(window=64, max_age=0.1, resync_time=0.05, resync_frames=1)


def test_strictly_newer_within_the_window() -> None:
    f = fresh()
    t = 10.0
    ts = lambda t: int(t * 1e6) & MASK32  # noqa: E731 - the sender's clock: ours, here
    assert f.check(MASK32 - 1, ts(t), t) == 0  # the first frame starts the stream
    assert f.check(MASK32, ts(t), t) == 0
    assert f.check(0, ts(t), t) == 0  # the counter wraps
    assert f.check(0, ts(t), t) == REPLAY
    assert f.check(MASK32, ts(t), t) == REPLAY
    assert f.check(3, ts(t), t) == 2  # two lost
    assert f.check(3 + 65, ts(t), t) == GAP
    assert f.check(3 + 64, ts(t) - 100_001, t) == STALE
    assert f.check(3 + 64, ts(t) - 99_000, t) == 63


@given(st.lists(st.integers(1, 64), min_size=1, max_size=50))
def test_every_loss_inside_the_window_is_counted(steps: list[int]) -> None:
    f = fresh()
    c, lost = 12345, 0
    f.check(c, 0, 0.0)
    for d in steps:
        c += d
        lost += f.check(c & MASK32, 0, 0.0)
    assert lost == sum(steps) - len(steps)


@given(st.integers(0, MASK32), st.integers(0, MASK32))
def test_an_old_counter_never_passes(start: int, replayed: int) -> None:
    """Whatever frame is replayed, it is accepted only if it is newer than the last and within the window."""
    f = fresh()
    f.check(start, 0, 0.0)
    d = (replayed - start) & MASK32
    verdict = f.check(replayed, 0, 0.0)
    assert (verdict >= 0) == (1 <= d <= 64)


def test_resync_needs_consecutive_frames_with_advancing_time() -> None:
    f = Freshness(resync_frames=3)
    assert [f.check(c, c * 1000, 0.0) for c in (7, 9, 10)] == [UNSYNCED] * 3
    assert f.check(11, 11_000, 0.0) == 0 and f.resynced and f.syncs == 1
    # after resync_time without an accepted frame, a new stream: again three in a row
    assert [f.check(c, 500_000 + c * 1000, 0.6) for c in (1, 2, 3)] == [UNSYNCED, UNSYNCED, 0]
    assert f.syncs == 2


def test_the_age_follows_a_slowly_drifting_sender_clock() -> None:
    f = fresh()
    t, ts = 0.0, 0
    for _ in range(20_000):  # 20 s with the sender's clock 100 ppm slow
        assert f.check(ts // 1000 + 1, ts, t) >= 0
        t += 0.001
        ts += 1000 - 0  # it stamps 1 ms per period...
        t += 1e-7  # ...while ours runs 100 ppm fast
    assert f.check(ts // 1000 + 1, ts - 99_000, t) >= 0  # 99 ms old by its own clock: still inside max_age


def write_key(tmp_path, text: str, mode: int) -> str:
    path = tmp_path / "bus.key"
    path.write_text(text)
    os.chmod(path, mode)
    return str(path)


def test_key_file(tmp_path) -> None:
    assert load_key(write_key(tmp_path, "00" * 32 + "\n", 0o600)) == bytes(32)
    assert load_key(write_key(tmp_path, "ab" * 16, 0o640)) == b"\xab" * 16
    for text, mode, reason in (("00" * 32, 0o644, "others read"), ("00" * 32, 0o620, "others read or write"),
                               ("zz" * 32, 0o600, "not hex"), ("00" * 8, 0o600, "16..64 bytes")):
        with pytest.raises(KeyFileError, match=reason.split()[0]) as exc:
            load_key(write_key(tmp_path, text, mode))
        assert "bus.key" in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(KeyFileError, match="No such file"):
        load_key(str(tmp_path / "missing.key"))
    os.mkfifo(tmp_path / "fifo.key", 0o600)
    with pytest.raises(KeyFileError, match="not a regular file"):
        load_key(str(tmp_path / "fifo.key"))
