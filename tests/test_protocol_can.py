"""CAN codec: round trips, scaling and limits, E2E refusal (CRC, freshness, MAC), ID mapping, cantools cross-check."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
    Status,
    Valve,
)
from hal.protocol.can_codec import FRAME_LENGTH, CanCodec, load_db
from hal.protocol.e2e import MASK32, crc32_e2e, mac

# Half the wire resolution of each scaled field (the DBC's scale / 2), written out independently.
TOL = {"x": 1e-6, "p1": 62.5, "p2": 62.5, "voltage": 1e-4, "uptime": 5e-4, "watchdog_timeout": 5e-4,
       "duration": 5e-4, "frequency": 5e-4}  # fmt: skip

f32 = st.floats(-(2.0**99), 2.0**99, width=32)  # inside the DBC range of +-1e30
status = st.integers(0, 127).map(Status)
state = st.sampled_from(DspState)
valve = st.sampled_from(Valve)

DSP_MSGS = st.one_of(
    st.builds(SensorFrame, st.integers(0, 2**32 - 1), st.floats(-0.02, 1.02), st.floats(0, 1e6), st.floats(0, 1e6), status),
    st.builds(Heartbeat, st.integers(0, 255), state, st.floats(0, 4294967.295)),
    st.builds(DspStatus, state, status, st.integers(0, 2**32 - 1), st.integers(0, 65535), st.integers(0, 255),
              st.integers(0, 255)),
    st.builds(Fault, st.integers(0, 255), f32),
)  # fmt: skip
PC_MSGS = st.one_of(
    st.builds(CommandFrame, st.integers(0, 2**32 - 1), st.floats(0, 10), valve, st.booleans()),
    st.builds(Heartbeat, st.integers(0, 255), state, st.floats(0, 4294967.295)),
    st.builds(DspConfig, st.floats(0.001, 10), valve, st.booleans()),
    st.builds(Inject, st.sampled_from([k for k in InjectKind if k != InjectKind.SINE]), f32, st.floats(0, 65.535)),
    st.builds(Inject, st.just(InjectKind.SINE), st.floats(0, 1310.7), st.floats(0, 65.535), st.floats(0, 65.535)),
)


def assert_close(got: Message, want: Message) -> None:
    assert type(got) is type(want)
    for f in dataclasses.fields(want):
        g, w = getattr(got, f.name), getattr(want, f.name)
        tol = 0.01 if (f.name == "magnitude" and want.kind == InjectKind.SINE) else TOL.get(f.name, 0.0)
        if isinstance(w, float) and tol:
            assert abs(g - w) <= tol * (1 + 1e-9), f.name
        else:
            assert g == w, f.name


class Clock:
    """A settable clock [s] shared by both codecs of a test: frames are stamped and aged by it."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


KEY = bytes(range(32))


def pair(base: int = 0x100, node: int = 1, key: bytes | None = None, clock: Clock | None = None
         ) -> tuple[CanCodec, CanCodec]:
    clock = clock or Clock()
    return CanCodec(base, node, "pc", key=key, clock=clock), CanCodec(base, node, "dsp", key=key, clock=clock)


def craft(codec: CanCodec, name: str, signals: int, counter: int, ts_us: int, key: bytes | None = None) -> tuple[int, bytes]:
    """A frame built from raw bits as an attacker who knows the protocol would: valid CRC (and MAC with the key)."""
    arb = codec.entries[name].arb_id
    body = bytearray((signals | (counter & MASK32) << 32 | (ts_us & MASK32) << 64).to_bytes(FRAME_LENGTH, "little"))
    if key is not None:
        body[24:] = mac(key, arb, bytes(body[4:24]))
    body[:4] = crc32_e2e(arb, bytes(body)).to_bytes(4, "little")
    return arb, bytes(body)


@given(DSP_MSGS)
def test_dsp_to_pc_round_trip(msg: Message) -> None:
    pc, dsp = pair()
    arb, data = dsp.encode(msg)
    assert len(data) == 32
    assert_close(pc.decode(arb, data), msg)
    assert pc.stats["decoded"] == 1


@given(PC_MSGS)
def test_pc_to_dsp_round_trip(msg: Message) -> None:
    pc, dsp = pair()
    arb, data = pc.encode(msg)
    assert_close(dsp.decode(arb, data), msg)


@given(st.one_of(DSP_MSGS, PC_MSGS))
def test_compiled_layout_matches_cantools(msg: Message) -> None:
    """cantools is the definition: it decodes our bytes to our values and re-encodes them bit for bit."""
    db = load_db()
    codec = CanCodec(0x100, 0)  # the DBC's own IDs
    arb, data = codec.encode(msg)
    ref = db.decode_message(arb, data, decode_choices=False)
    ours = codec.signal_values(arb, data)
    assert ours.keys() == ref.keys()
    for name, v in ref.items():
        assert ours[name] == pytest.approx(v, rel=1e-12, abs=1e-12), name
    assert db.encode_message(arb, ref) == data
    assert ref["CRC"] == int.from_bytes(data[:4], "little") == crc32_e2e(arb, data)
    assert ref["Counter"] == codec.tx_counter and ref["MAC"] == 0


ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-2**40, 2**40))


@given(st.data())
def test_the_fast_pack_is_the_field_by_field_pack(data: st.DataObject) -> None:
    """Every layout's pack (the plain unsigned ones take a fast path) gives the bits, or the
    refusal, of packing field by field, in range or not, NaN and infinities included."""
    codec = CanCodec(0x100, 0)
    for entry in codec.entries.values():
        for layout, _, _ in entry.layouts.values():
            values = data.draw(st.lists(ANY_FLOAT, min_size=len(layout.fields), max_size=len(layout.fields)))
            for strict in (True, False):
                try:
                    want: object = layout.pack_fields(values, strict)
                except (ValueError, OverflowError) as exc:
                    want = type(exc)
                try:
                    got: object = layout.pack(values, strict)
                except (ValueError, OverflowError) as exc:
                    got = type(exc)
                assert got == want, (entry.name, values, strict)


def test_scaling_and_limits_on_the_wire() -> None:
    pc, dsp = pair(node=0)
    arb, data = dsp.encode(SensorFrame(9, 1.02, 1e6, 0.0, Status.END_STOP))
    sig = pc.signal_values(arb, data)
    assert sig == {"CRC": int.from_bytes(data[:4], "little"), "Counter": dsp.tx_counter, "Timestamp": 100.0 % 4294.967296,
                   "MAC": 0, "Seq": 9, "Status": 16, "Position": pytest.approx(1.02), "P1": 1e6, "P2": 0.0}  # fmt: skip
    # 2 um position, 125 Pa pressure and 0.2 mV voltage steps
    x0 = pc.decode(*dsp.encode(SensorFrame(1, 0.5, 1e5, 1e5))).x
    x1 = pc.decode(*dsp.encode(SensorFrame(2, 0.5 + 2e-6, 1e5 + 125, 1e5))).x
    assert x1 - x0 == pytest.approx(2e-6, abs=1e-12)
    v = dsp.decode(*pc.encode(CommandFrame(0, 10.0, Valve.A))).voltage
    assert v == pytest.approx(10.0, abs=1e-12)
    for bad in (SensorFrame(3, 1.03, 1e5, 1e5), SensorFrame(3, 0.1, 1.01e6, 1e5), SensorFrame(3, -0.021, 1e5, 1e5),
                SensorFrame(3, math.nan, 1e5, 1e5)):  # fmt: skip
        with pytest.raises(ValueError):
            dsp.encode(bad)
    for bad_cmd in (CommandFrame(0, 10.01, Valve.A), CommandFrame(0, -0.01, Valve.A)):
        with pytest.raises(ValueError):
            pc.encode(bad_cmd)
    with pytest.raises(ValueError):
        pc.encode(DspConfig(0.0, Valve.B))
    with pytest.raises(ValueError):
        pc.encode(Inject(InjectKind.SINE, 2000.0, 1.0, 1.0))


def test_out_of_range_values_are_rejected_by_the_receiver() -> None:
    clock = Clock()
    pc, dsp = pair(clock=clock)
    # a DSP saturating like an ADC: the wire carries 12 V, the receiver refuses it
    arb, data = pc.encode(CommandFrame(0, 12.0, Valve.A), strict=False)
    assert dsp.decode(arb, data) is None
    arb, data = dsp.encode(SensorFrame(0, 5.0, 2e6, 1e5), strict=False)
    assert pc.decode(arb, data) is None
    # a raw DspState 5 and a DSP watchdog of 0 ms, with valid CRC and a fresh counter
    ts = int(clock.t * 1e6)
    assert pc.decode(*craft(dsp, "DspStatus", 5 << 96, dsp.tx_counter + 1, ts)) is None
    assert dsp.decode(*craft(pc, "DspConfig", 1 << 96, pc.tx_counter + 1, ts)) is None
    assert dsp.stats["out_of_range"] == 2 and pc.stats["out_of_range"] == 2
    # the freshness consumed the rejected frames: the next good one (counter + 2) shows one loss, ours
    dsp.tx_counter += 1
    assert pc.decode(*dsp.encode(SensorFrame(1, 0.1, 1e5, 1e5))).seq == 1
    assert pc.stats["lost"] == 0


def test_every_single_bit_flip_is_refused() -> None:
    pc, dsp = pair()
    arb, data = dsp.encode(SensorFrame(7, 0.25, 4e5, 1.5e5, Status.WATCHDOG))
    for bit in range(8 * FRAME_LENGTH):
        flipped = (int.from_bytes(data, "little") ^ (1 << bit)).to_bytes(FRAME_LENGTH, "little")
        assert pc.decode(arb, flipped) is None
    assert pc.stats["crc"] == 8 * FRAME_LENGTH and pc.stats["decoded"] == 0
    assert pc.decode(arb, data) is not None  # the intact frame still goes through


@given(st.data())
def test_any_mutation_of_a_frame_is_refused(data: st.DataObject) -> None:
    """Changed bytes, a changed ID, a shorter or longer frame: never decoded (with and without a MAC)."""
    key = data.draw(st.sampled_from([None, KEY]))
    pc, dsp = pair(key=key)
    msg = data.draw(DSP_MSGS)
    arb, frame = dsp.encode(msg)
    kind = data.draw(st.sampled_from(["bytes", "id", "length"]))
    if kind == "bytes":
        mask = data.draw(st.binary(min_size=FRAME_LENGTH, max_size=FRAME_LENGTH).filter(any))
        frame = bytes(a ^ b for a, b in zip(frame, mask))
    elif kind == "id":
        arb = data.draw(st.integers(0, 0x7FF).filter(lambda a: a != arb))
    else:
        frame = data.draw(st.binary(max_size=64).filter(lambda b: len(b) != FRAME_LENGTH).map(lambda b: (frame + b)[:len(b)]))
    assert pc.decode(arb, frame) is None
    assert pc.stats["decoded"] == 0


@settings(max_examples=500)  # cheap, and a tag with one byte set at one place is 1 case in ~130
@given(st.data())
def test_the_verdict_on_crc_and_mac_is_the_e2e_definition(data: st.DataObject) -> None:
    """The codec checks CRC and tag on the frame read as one integer; whatever the tag (intact,
    zero, one byte set, random) and the CRC (kept or re-sealed over the change), bytes or bytearray (what
    python-can hands over), it takes exactly the frames hal.protocol.e2e's definition takes."""
    key = data.draw(st.sampled_from([None, KEY]))
    pc, dsp = pair(key=key)
    arb, sealed = dsp.encode(data.draw(DSP_MSGS))
    frame = bytearray(sealed)
    tag = data.draw(st.sampled_from(["intact", "zero", "one byte", "random"]))
    if tag in ("zero", "one byte"):
        frame[24:] = bytes(8)
        if tag == "one byte":
            frame[24 + data.draw(st.integers(0, 7))] = data.draw(st.integers(1, 255))
    elif tag == "random":
        frame[24:] = data.draw(st.binary(min_size=8, max_size=8))
    if data.draw(st.booleans()):
        frame[:4] = crc32_e2e(arb, bytes(frame)).to_bytes(4, "little")
    crc_ok = int.from_bytes(frame[:4], "little") == crc32_e2e(arb, bytes(frame))
    tag_ok = bytes(frame[24:]) == (bytes(8) if key is None else mac(key, arb, bytes(frame[4:24])))
    kind = data.draw(st.sampled_from([bytes, bytearray]))
    assert (pc.decode(arb, kind(frame)) is not None) == (crc_ok and tag_ok)
    assert pc.stats["crc"] == (not crc_ok) and pc.stats["mac"] == (crc_ok and not tag_ok)


def test_crc_binds_the_frame_to_its_id() -> None:
    pc, dsp = pair()
    _, data = pc.encode(CommandFrame(0, 5.0, Valve.A))
    assert dsp.decode(dsp.entries["DspConfig"].arb_id, data) is None
    assert dsp.stats["crc"] == 1


def test_replayed_late_and_repeated_frames_are_refused() -> None:
    pc, dsp = pair()
    frames = [dsp.encode(SensorFrame(s, 0.1, 2e5, 2e5)) for s in range(6)]
    got = [pc.decode(*frames[i]) for i in (0, 1, 2, 2, 4, 3, 5, 1)]
    assert [m.seq if m else None for m in got] == [0, 1, 2, None, 4, None, 5, None]
    assert pc.stats["replay"] == 3
    assert pc.stats["lost"] == 1  # frame 3 missing when 4 came; its late arrival is not taken


def test_a_replayed_capture_cannot_fill_a_gap() -> None:
    """The measured attack: frames 0.5 s old replayed into a live stream, some where a frame was lost."""
    clock = Clock()
    pc, dsp = pair(clock=clock)
    capture = []
    for k in range(500):
        capture.append(dsp.encode(SensorFrame(k, 0.1, 2e5, 2e5)))
        clock.t += 0.001
    for f in capture:
        pc.decode(*f)
    accepted = 0
    for k in range(500, 2000):
        clock.t += 0.001
        frame = dsp.encode(SensorFrame(k, 0.2, 2e5, 2e5))
        if k % 10:  # every tenth live frame is lost: a gap for the replay to fill
            accepted += pc.decode(*frame) is not None
        accepted += pc.decode(*capture[k % 500]) is not None
    assert accepted == 1500 - 150  # the live frames only, none of the 1500 replayed
    assert pc.stats["replay"] == 1500 and pc.stats["lost"] == 150


def test_frames_too_far_ahead_or_too_old_are_refused() -> None:
    clock = Clock()
    pc, dsp = pair(clock=clock)
    assert pc.decode(*dsp.encode(SensorFrame(0, 0.1, 2e5, 2e5))) is not None
    ts = int(clock.t * 1e6)
    sensor = 62000 << 103 | 1600 << 122 | 1600 << 135  # x = 0.1 m, 2e5 Pa
    assert pc.decode(*craft(dsp, "SensorFrame", sensor, dsp.tx_counter + 1001, ts)) is None  # beyond the window
    assert pc.decode(*craft(dsp, "SensorFrame", sensor, dsp.tx_counter + 1000, ts - 100_001)) is None  # 0.1 s old
    assert (pc.stats["gap"], pc.stats["stale"]) == (1, 1)
    assert pc.decode(*craft(dsp, "SensorFrame", sensor, dsp.tx_counter + 1000, ts - 90_000)) is not None
    assert pc.stats["lost"] == 999


def test_a_restarted_sender_is_taken_after_resync_time() -> None:
    clock = Clock()
    pc, dsp = pair(clock=clock)
    assert pc.decode(*dsp.encode(SensorFrame(0, 0.1, 2e5, 2e5))) is not None
    dsp2 = CanCodec(0x100, 1, "dsp", clock=clock)  # a new session: a new random counter
    clock.t += 0.01
    assert pc.decode(*dsp2.encode(SensorFrame(0, 0.1, 2e5, 2e5))) is None  # refused while the old stream lives
    clock.t += 0.5  # rig.e2e.resync_time without an accepted frame
    assert pc.decode(*dsp2.encode(SensorFrame(1, 0.1, 2e5, 2e5))) is not None
    assert pc.stats["resync"] == 2 and pc.fresh["dsp"].syncs == 2


def test_mac_refuses_a_forgery_with_a_valid_crc_and_counter() -> None:
    clock = Clock()
    pc, dsp = pair(key=KEY, clock=clock)
    assert dsp.decode(*pc.encode(CommandFrame(1, 1.0, Valve.B))) is not None
    ts = int(clock.t * 1e6)
    forged = 1 << 96 | 49500 << 112  # valve A, 9.9 V
    assert dsp.decode(*craft(pc, "CommandFrame", forged, pc.tx_counter + 1, ts)) is None  # no key: no valid MAC
    assert dsp.decode(*craft(pc, "CommandFrame", forged, pc.tx_counter + 1, ts, key=bytes(32))) is None  # wrong key
    assert dsp.stats["mac"] == 2
    assert dsp.decode(*craft(pc, "CommandFrame", forged, pc.tx_counter + 1, ts, key=KEY)).voltage == pytest.approx(9.9)
    # without a key on the receiver, a frame that carries a MAC is refused, not taken unchecked
    plain = CanCodec(0x100, 1, "dsp", clock=clock)
    assert plain.decode(*pc.encode(CommandFrame(2, 1.0, Valve.B))) is None and plain.stats["mac"] == 1


def test_wrong_length_unknown_id_and_wrong_direction() -> None:
    pc, dsp = pair()
    arb, data = dsp.encode(SensorFrame(0, 0.1, 2e5, 2e5))
    assert pc.decode(arb, data[:31]) is None
    assert pc.decode(arb, data + b"\0") is None
    assert pc.decode(0x7FF, data) is None
    assert pc.decode(arb + 1, data) is None  # node 2's frame on node 1's codec
    cmd_arb, cmd = pc.encode(CommandFrame(0, 1.0, Valve.B))
    assert pc.decode(cmd_arb, cmd) is None  # a PC never accepts commands
    assert {k: pc.stats[k] for k in ("bad_length", "unknown_id", "wrong_direction", "decoded")} == {
        "bad_length": 2, "unknown_id": 2, "wrong_direction": 1, "decoded": 0}  # fmt: skip


@pytest.mark.parametrize(("base", "node"), [(0x100, 0), (0x100, 15), (0x200, 3), (0x700, 15)])
def test_ids_follow_base_and_node(base: int, node: int) -> None:
    db = load_db()
    codec = CanCodec(base, node)
    for m in db.messages:
        assert codec.entries[m.name].arb_id == base + (m.frame_id - 0x100) + node
    assert CanCodec(base, node, "pc").rx_ids() == sorted(
        base + off * 16 + node for off in (0, 2, 6, 7))  # Fault, SensorFrame, HeartbeatDsp, DspStatus


def test_ids_beyond_11_bits_are_refused() -> None:
    with pytest.raises(ValueError, match="beyond 11 bits"):
        CanCodec(0x790, 1)
    with pytest.raises(ValueError, match="role"):
        CanCodec(0x100, 1, "plc")  # type: ignore[arg-type]


def test_heartbeat_ids_per_role_and_one_counter_per_sender() -> None:
    pc, dsp = pair()
    hb = Heartbeat(1, DspState.ACTIVE, 3.0)
    assert pc.encode(hb)[0] == 0x151 and dsp.encode(hb)[0] == 0x161
    start = pc.tx_counter
    counters = [int.from_bytes(pc.encode(m)[1][4:8], "little") for m in (hb, CommandFrame(0, 1.0, Valve.B), hb)]
    assert counters == [(start + k) & MASK32 for k in (1, 2, 3)]
    assert CanCodec(0x100, 1, "pc").tx_counter != CanCodec(0x100, 1, "pc").tx_counter  # random per session
