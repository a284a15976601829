"""A kernel receive filter for python-can's udp_multicast: only the other side's IDs reach us.

On udp_multicast every bus hears every frame on the group, its own included (the group loops
it back), and python-can unpacks each datagram (select, recvmsg, msgpack, can.Message) before
the link can drop it: our own command came back every cycle and cost as much to read as the
sensor frame. socketcan filters by ID in the kernel; this does the same for udp_multicast
with a classic BPF socket filter (SO_ATTACH_FILTER) on the bus's socket, without touching
the library. A datagram in python-can's own layout (can.interfaces.udp_multicast.utils.
pack_message: a msgpack map of 11 whose first keys are "timestamp", a float64, and
"arbitration_id") whose ID this side does not receive is dropped before it is queued.
Anything else (another layout, a datagram that is not msgpack) passes, and the link counts
it as before (malformed, unknown_id, echo). A UDP socket's filter sees the datagram from its
UDP header on: the payload starts at byte 8.
"""

from __future__ import annotations

import ctypes
import socket
import struct
from collections.abc import Iterable

SO_ATTACH_FILTER = 26  # <asm-generic/socket.h>; the socket module does not export it
_PAYLOAD = 8  # the UDP header
# python-can's datagram up to the ID: fixmap(11), "timestamp", float64 (8 bytes, any), "arbitration_id"
_HEAD = ((0, b"\x8b\xa9timestamp\xcb"), (20, b"\xaearbitration_id"))
_ID = _PAYLOAD + 35  # the ID's msgpack type: positive fixint, uint8 (0xcc), uint16 (0xcd), uint32 (0xce)
MAX_IDS = 64

# classic BPF (<linux/filter.h>): BPF_LD|size|BPF_ABS, BPF_JMP|op|BPF_K, BPF_RET|BPF_K
LD = {4: 0x20, 2: 0x28, 1: 0x30}
LD_LEN = 0x80  # BPF_LD|BPF_W|BPF_LEN: A = the datagram's length, from the UDP header on
JEQ, JGE, JA, RET = 0x15, 0x35, 0x05, 0x06
ACCEPT, DROP = 0xFFFFFFFF, 0

Insn = tuple[int, int, int, int]  # code, jt, jf, k


def program(rx_ids: Iterable[int]) -> list[Insn]:
    """The filter: drop a python-can datagram whose ID is not in ``rx_ids``, accept the rest."""
    ids = sorted(set(rx_ids))
    if not 1 <= len(ids) <= MAX_IDS or not all(0 <= i <= 0x7FF for i in ids):
        raise ValueError(f"udp filter: 1..{MAX_IDS} standard IDs expected, got {ids}")
    # (code, jt label, jf label, k); a label is an instruction index name resolved below
    # A load beyond the datagram's end would drop it: a short one passes before any load.
    asm: list[tuple[int, str | None, str | None, int]] = [(LD_LEN, None, None, 0), (JGE, None, "accept", _ID + 3)]
    for offset, expected in _HEAD:
        i = 0
        while i < len(expected):
            size = 4 if len(expected) - i >= 4 else 2 if len(expected) - i >= 2 else 1
            asm.append((LD[size], None, None, _PAYLOAD + offset + i))
            asm.append((JEQ, None, "accept", int.from_bytes(expected[i:i + size], "big")))
            i += size
    asm += [
        (LD[1], None, None, _ID),
        (JEQ, None, "not16", 0xCD),
        (LD[2], None, None, _ID + 1),
        (JA, None, None, -1),  # -1: to "table"
        (JEQ, None, "not8", 0xCC),  # not16
        (LD[1], None, None, _ID + 1),
        (JA, None, None, -1),
        (JEQ, "drop", None, 0xCE),  # not8: a 29-bit ID of 2^16 or more, never one of ours
        (JGE, "accept", None, 0x80),  # a fixint is the ID itself; any other type is not python-can's
    ]
    labels = {"not16": len(asm) - 5, "not8": len(asm) - 2, "table": len(asm)}
    asm += [(JEQ, "accept", None, i) for i in ids]
    asm += [(RET, None, None, DROP), (RET, None, None, ACCEPT)]
    labels["drop"], labels["accept"] = len(asm) - 2, len(asm) - 1
    out: list[Insn] = []
    for pc, (code, jt, jf, k) in enumerate(asm):
        rel = lambda label: 0 if label is None else labels[label] - pc - 1
        if code == JA:
            k = labels["table"] - pc - 1
        out.append((code, rel(jt), rel(jf), k))
    assert all(0 <= jt <= 255 and 0 <= jf <= 255 for _, jt, jf, _ in out)
    return out


def attach(fd: int, rx_ids: Iterable[int]) -> None:
    """Attach the filter to the socket ``fd`` (shared by every descriptor of it). OSError if
    the kernel refuses it (then nothing changed: the link filters in Python, as before)."""
    prog = program(rx_ids)
    insns = b"".join(struct.pack("HBBI", *i) for i in prog)
    buf = ctypes.create_string_buffer(insns, len(insns))
    fprog = struct.pack("HL", len(prog), ctypes.addressof(buf))  # struct sock_fprog
    sock = socket.socket(fileno=fd)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)  # the kernel copies the program
    finally:
        sock.detach()  # the descriptor stays the bus's
