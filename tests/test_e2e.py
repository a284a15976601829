"""CRC-8 / CRC-16 and the rolling-counter classification."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hal.protocol.e2e import OUT_OF_ORDER, REPEATED, CounterCheck, crc8, crc8_e2e, crc16


def crc8_bitwise(data: bytes) -> int:
    """Reference CRC-8 SAE J1850, bit by bit (poly 0x1D, init 0xFF, xorout 0xFF)."""
    c = 0xFF
    for b in data:
        c ^= b
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
    return c ^ 0xFF


def crc16_bitwise(data: bytes) -> int:
    c = 0xFFFF
    for b in data:
        c ^= b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
    return c


def test_check_values() -> None:
    # the catalogued check values of CRC-8/SAE-J1850 and CRC-16/CCITT-FALSE
    assert crc8(b"123456789") == 0x4B
    assert crc16(b"123456789") == 0x29B1
    assert crc8(b"") == 0x00


@given(st.binary(max_size=64))
def test_crc_tables_match_bitwise_reference(data: bytes) -> None:
    assert crc8(data) == crc8_bitwise(data)
    assert crc16(data) == crc16_bitwise(data)


@given(st.integers(0, 0x7FF), st.binary(min_size=8, max_size=8))
def test_e2e_crc_covers_data_id_then_payload(data_id: int, data: bytes) -> None:
    assert crc8_e2e(data_id, data) == crc8(data_id.to_bytes(2, "little") + data[1:])
    # byte 0 is where the CRC goes: it is not part of the protected data
    assert crc8_e2e(data_id, b"\x00" + data[1:]) == crc8_e2e(data_id, b"\xff" + data[1:])


def test_e2e_crc_detects_every_one_and_two_bit_error() -> None:
    data_id, data = 0x121, bytes.fromhex("00150400096c0237")
    ref = crc8_e2e(data_id, data)
    word = int.from_bytes(data_id.to_bytes(2, "little") + data[1:], "little")
    nbits = 8 * 9
    missed = 0
    for i in range(nbits):
        for j in range(i, nbits):
            flipped = (word ^ (1 << i) ^ (1 << j) if i != j else word ^ (1 << i)).to_bytes(9, "little")
            fid = int.from_bytes(flipped[:2], "little")
            missed += crc8_e2e(fid, b"\x00" + flipped[2:]) == ref
    assert missed == 0


def test_counter_ok_and_wrap() -> None:
    cc = CounterCheck(4)
    verdicts = [cc.check(k % 16) for k in range(40)]
    assert verdicts == [0] * 40
    assert cc.counts == {"ok": 40, "repeated": 0, "out_of_order": 0, "lost": 0, "resync": 0}


@pytest.mark.parametrize("n_lost", range(1, 12))
def test_counter_lost_n(n_lost: int) -> None:
    cc = CounterCheck(4)
    cc.check(14)
    assert cc.check((15 + n_lost) % 16) == n_lost
    assert cc.check((16 + n_lost) % 16) == 0
    assert cc.counts["lost"] == n_lost


def test_counter_repeated_and_out_of_order() -> None:
    cc = CounterCheck(4)
    for c in (3, 4, 5):
        assert cc.check(c) == 0
    assert cc.check(5) == REPEATED
    assert cc.check(4) == OUT_OF_ORDER  # one older than the last
    assert cc.check(6) == 0  # the stream goes on; the late frame did not move it
    assert cc.check(3) == OUT_OF_ORDER
    assert cc.counts == {"ok": 4, "repeated": 1, "out_of_order": 2, "lost": 0, "resync": 0}


def test_counter_resynchronises_after_silence() -> None:
    cc = CounterCheck(4)
    cc.check(8)
    # after a long silence the peer resumes at 6: looks 2 older, rejected ...
    assert cc.check(6) == OUT_OF_ORDER
    # ... but the next one follows on from it: the check accepts the new stream
    assert cc.check(7) >= 0
    assert cc.resynced
    assert cc.check(8) == 0 and not cc.resynced
    assert cc.counts["resync"] == 1


def test_counter_reset_and_bounds() -> None:
    cc = CounterCheck(4)
    cc.check(1)
    cc.reset()
    assert cc.check(1) == 0  # the first after a reset is never a repeat
    with pytest.raises(ValueError):
        CounterCheck(4, max_delta=16)


@given(st.lists(st.integers(0, 11), min_size=1, max_size=200))
def test_counter_counts_every_gap_exactly(gaps: list[int]) -> None:
    """A stream with up to 11 frames dropped at a time: each loss is counted exactly."""
    cc = CounterCheck(4)
    seq = 0
    cc.check(0)
    for g in gaps:
        seq += g + 1
        assert cc.check(seq % 16) == g
    assert cc.counts["lost"] == sum(gaps)
    assert cc.counts["ok"] == len(gaps) + 1
