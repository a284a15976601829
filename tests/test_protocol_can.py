"""CAN codec: round trips, scaling and limits, E2E rejection, ID mapping, cantools cross-check."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given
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
from hal.protocol.can_codec import CanCodec, load_db
from hal.protocol.e2e import crc8_e2e

# Half the wire resolution of each scaled field (the DBC's scale / 2), written out independently.
TOL = {"x": 1e-6, "p1": 62.5, "p2": 62.5, "voltage": 1e-4, "uptime": 5e-4, "watchdog_timeout": 5e-4,
       "duration": 5e-4, "frequency": 5e-4}  # fmt: skip

f32 = st.floats(-(2.0**99), 2.0**99, width=32)  # inside the DBC range of +-1e30
status = st.integers(0, 127).map(Status)
state = st.sampled_from(DspState)
valve = st.sampled_from(Valve)

DSP_MSGS = st.one_of(
    st.builds(SensorFrame, st.integers(0, 15), st.floats(-0.02, 1.02), st.floats(0, 1e6), st.floats(0, 1e6), status),
    st.builds(Heartbeat, st.integers(0, 255), state, st.floats(0, 4294967.295)),
    st.builds(DspStatus, state, status, st.integers(0, 65535), st.integers(0, 255), st.integers(0, 255),
              st.integers(0, 255)),
    st.builds(Fault, st.integers(0, 255), f32),
)  # fmt: skip
PC_MSGS = st.one_of(
    st.builds(CommandFrame, st.integers(0, 15), st.floats(0, 10), valve, st.booleans()),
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


def pair(base: int = 0x100, node: int = 1) -> tuple[CanCodec, CanCodec]:
    return CanCodec(base, node, "pc"), CanCodec(base, node, "dsp")


@given(DSP_MSGS)
def test_dsp_to_pc_round_trip(msg: Message) -> None:
    pc, dsp = pair()
    arb, data = dsp.encode(msg)
    assert len(data) == 8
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
    assert ref["CRC"] == data[0] == crc8_e2e(arb, data)


def test_scaling_and_limits_on_the_wire() -> None:
    pc, dsp = pair(node=0)
    arb, data = dsp.encode(SensorFrame(0, 1.02, 1e6, 0.0, Status.END_STOP))
    sig = pc.signal_values(arb, data)
    assert sig == {"CRC": data[0], "Counter": 0, "Status": 16, "Position": pytest.approx(1.02),
                   "P1": 1e6, "P2": 0.0}  # fmt: skip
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
    pc, dsp = pair()
    # a DSP saturating like an ADC: the wire carries 12 V, the receiver refuses it
    arb, data = pc.encode(CommandFrame(0, 12.0, Valve.A), strict=False)
    assert dsp.decode(arb, data) is None
    arb, data = dsp.encode(SensorFrame(0, 5.0, 2e6, 1e5), strict=False)
    assert pc.decode(arb, data) is None
    # a raw DspState 5 and a DSP watchdog of 0 ms (every Inject kind of the 4 bits is in use), with
    # valid CRC and counter
    for name, codec, rx, raw in (("DspStatus", dsp, pc, 5 << 12 | 2 << 8), ("DspConfig", pc, dsp, 1 << 8)):
        arb = codec.entries[name].arb_id
        data = bytearray(raw.to_bytes(8, "little"))
        data[0] = crc8_e2e(arb, data)
        assert rx.decode(arb, bytes(data)) is None
    assert dsp.stats["out_of_range"] == 2 and pc.stats["out_of_range"] == 2
    # the counter consumed the rejected frames: the next good one shows no loss
    assert pc.decode(*dsp.encode(SensorFrame(1, 0.1, 1e5, 1e5))).seq == 1
    assert pc.stats["lost"] == 0


def test_every_single_bit_flip_is_rejected() -> None:
    pc, dsp = pair()
    arb, data = dsp.encode(SensorFrame(7, 0.25, 4e5, 1.5e5, Status.WATCHDOG))
    for bit in range(64):
        flipped = (int.from_bytes(data, "little") ^ (1 << bit)).to_bytes(8, "little")
        assert pc.decode(arb, flipped) is None
    assert pc.stats["bad_crc"] == 64 and pc.stats["decoded"] == 0
    assert pc.decode(arb, data) is not None  # the intact frame still goes through


def test_crc_binds_the_frame_to_its_id() -> None:
    pc, dsp = pair()
    _, data = pc.encode(CommandFrame(0, 5.0, Valve.A))
    assert dsp.decode(dsp.entries["DspConfig"].arb_id, data) is None
    assert dsp.stats["bad_crc"] == 1


def test_repeated_and_out_of_order_frames_are_rejected() -> None:
    pc, dsp = pair()
    frames = [dsp.encode(SensorFrame(s, 0.1, 2e5, 2e5)) for s in range(6)]
    got = [pc.decode(*frames[i]) for i in (0, 1, 2, 2, 4, 3, 5)]
    assert [m.seq if m else None for m in got] == [0, 1, 2, None, 4, None, 5]
    assert pc.stats["repeated"] == 1
    assert pc.stats["out_of_order"] == 1
    assert pc.stats["lost"] == 1  # frame 3 missing when 4 came; its late arrival is not taken


def test_seq_unwraps_so_every_lost_frame_is_counted() -> None:
    pc, dsp = pair()
    sent = [s for s in range(500) if s % 7 not in (3, 4) and s % 50 not in range(20, 28)]
    seqs = [pc.decode(*dsp.encode(SensorFrame(s, 0.1, 2e5, 2e5))).seq for s in sent]
    assert seqs == sent
    assert pc.stats["lost"] == 499 - len(sent) + 1


def test_wrong_length_unknown_id_and_wrong_direction() -> None:
    pc, dsp = pair()
    arb, data = dsp.encode(SensorFrame(0, 0.1, 2e5, 2e5))
    assert pc.decode(arb, data[:7]) is None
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


def test_heartbeat_ids_per_role_and_counters_per_message() -> None:
    pc, dsp = pair()
    hb = Heartbeat(1, DspState.ACTIVE, 3.0)
    assert pc.encode(hb)[0] == 0x151 and dsp.encode(hb)[0] == 0x161
    # rolling counters of non-sequenced messages step per message type
    counters = [pc.encode(hb)[1][1] & 0xF for _ in range(17)]
    assert counters == [(2 + k) % 16 for k in range(17)]
    assert pc.encode(DspConfig(0.1, Valve.B))[1][1] & 0xF == 1
