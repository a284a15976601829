"""Serial codec: COBS, the frame format, and resynchronisation after garbage."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.messages import CommandFrame, DspState, DspStatus, Fault, Heartbeat, SensorFrame, Status, Valve
from hal.protocol.e2e import crc16
from hal.protocol.can_codec import CanCodec
from hal.protocol.serial_codec import SerialCodec, StreamDecoder, cobs_decode, cobs_encode


@given(st.binary(max_size=600))
def test_cobs_round_trip_without_zeros(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(enc) == data


def test_cobs_known_vectors() -> None:
    # from the COBS paper / Wikipedia examples
    assert cobs_encode(b"\x00") == b"\x01\x01"
    assert cobs_encode(b"\x00\x00") == b"\x01\x01\x01"
    assert cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert cobs_encode(bytes(range(1, 255))) == b"\xff" + bytes(range(1, 255)) + b"\x01"
    assert cobs_decode(b"\x05\x11") is None  # the code runs past the end
    assert cobs_decode(b"\x02\x00") is None


def test_frame_layout() -> None:
    tx = SerialCodec(0x100, 1, "dsp")
    wire = tx.encode(SensorFrame(3, 0.2, 3e5, 1e5))
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    record = cobs_decode(wire[1:-1])
    assert len(record) == 36
    assert int.from_bytes(record[:2], "little") == 0x121
    assert int.from_bytes(record[34:], "big") == crc16(record[:34])
    # the CAN FD frame inside, unchanged: the CAN codec reads it
    m = CanCodec(0x100, 1, "pc").decode(0x121, record[2:34])
    assert (m.seq, m.p1, m.p2) == (3, 3e5, 1e5) and m.x == pytest.approx(0.2, abs=1e-6)


def test_round_trip_and_chunking() -> None:
    tx, rx = SerialCodec(0x100, 1, "dsp"), SerialCodec(0x100, 1, "pc")
    msgs = [SensorFrame(k, 0.001 * k, 2e5 + k, 3e5, Status.NONE) for k in range(20)]
    msgs += [Heartbeat(1, DspState.ACTIVE, 1.5), DspStatus(DspState.SAFE, Status.WATCHDOG, 10, 2, 1), Fault(3, 0.5)]
    stream = b"".join(tx.encode(m) for m in msgs)
    got = [m for b in stream for m in rx.feed(bytes([b]))]  # one byte at a time
    assert [type(m) for m in got] == [type(m) for m in msgs]
    assert [m.seq for m in got[:20]] == list(range(20))
    assert got[20:] == msgs[20:]
    assert rx.stats["frames"] == len(msgs) and rx.stats["bad_frames"] == 0


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.binary(max_size=40), st.booleans()), min_size=1, max_size=30), st.integers(1, 64))
def test_garbage_between_frames_is_dropped_and_every_intact_frame_decoded(
    chunks: list[tuple[bytes, bool]], feed_size: int
) -> None:
    tx, rx = SerialCodec(0x100, 1, "dsp"), SerialCodec(0x100, 1, "pc")
    stream, want, seq = b"", [], 0
    for garbage, with_frame in chunks:
        stream += garbage
        if with_frame:
            msg = SensorFrame(seq, 0.01 * (seq % 90), 1e5 + 125 * seq, 2e5, Status(seq % 128))
            want.append(msg)
            stream += tx.encode(msg)
            seq += 1
    stream += b"\0"  # what the next frame would start with: ends trailing garbage
    got = []
    for i in range(0, len(stream), feed_size):
        got += rx.feed(stream[i : i + feed_size])
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.seq == w.seq and g.status == w.status
        assert g.x == pytest.approx(w.x, abs=1e-6) and g.p1 == pytest.approx(w.p1, abs=62.5)
    # every garbage byte that is not a delimiter is counted, once
    assert rx.stats["garbage_bytes"] == sum(len(g) - g.count(0) for g, _ in chunks)
    assert rx.stats["lost"] == 0


@given(st.binary(max_size=2000))
def test_random_bytes_never_raise_and_never_decode(data: bytes) -> None:
    rx = SerialCodec(0x100, 1, "pc")
    assert rx.feed(data) == []
    assert rx.stats["garbage_bytes"] <= len(data)


def test_corrupted_frame_is_dropped_and_the_next_still_decoded() -> None:
    tx, rx = SerialCodec(0x100, 1, "pc"), SerialCodec(0x100, 1, "dsp")
    a, b = tx.encode(CommandFrame(0, 2.0, Valve.A)), tx.encode(CommandFrame(1, 3.0, Valve.B))
    for pos in range(1, len(a) - 1):
        for bit in range(8):
            bad = bytearray(a)
            bad[pos] ^= 1 << bit
            rx.feed(bytes(bad))
    assert rx.stats["frames"] == 0  # no corrupted frame got to the CAN layer at all
    assert rx.stats["bad_frames"] >= 8 * (len(a) - 2)
    got = rx.feed(b)
    assert got == [CommandFrame(1, 3.0, Valve.B, True)]


def test_long_garbage_without_delimiter_does_not_grow_the_buffer() -> None:
    rx = StreamDecoder(SerialCodec(0x100, 1, "pc").can)
    for _ in range(1000):
        assert rx.feed(b"\x55" * 100) == []
    assert len(rx._buf) <= 13
    assert rx.stats["garbage_bytes"] > 99_000
    assert rx.feed(SerialCodec(0x100, 1, "dsp").encode(Fault(1, 2.0))) == [Fault(1, 2.0)]
