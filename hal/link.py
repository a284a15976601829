"""The link between the PC and the DSP: one base class, drivers that only move wire units.

Following python-can's BusABC, the public ``send``/``poll`` live here and do the shared work
(direction check, encoding, decoding, end-to-end checks through the codec, statistics, the
open/closed lifecycle); a driver implements only ``_send_raw``, ``_recv_raw`` and ``_close``.
A wire unit is whatever the driver's codec speaks: an (arbitration_id, data) pair for CAN,
a chunk of bytes for a serial stream.

Nothing the bus delivers ends the caller's loop: a frame that fails a check is counted by
the codec (hal.protocol.can_codec.refusals groups the reasons), a unit the driver cannot
even parse is counted as ``malformed`` and a failing bus call as ``bus_errors``. Each
``poll`` reads at most ``max_rx`` wire units, so a flood costs a bounded time per cycle;
what it leaves waits for the next poll (or is dropped by the kernel, and counted as lost).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from typing import TYPE_CHECKING, Any, Protocol

from hal.messages import (
    CommandFrame,
    DspConfig,
    DspStatus,
    Fault,
    Heartbeat,
    Inject,
    Message,
    SensorFrame,
)
from hal.protocol.can_codec import Role
from pneuservo.errors import RigError
from hal.resource import Closeable

if TYPE_CHECKING:
    from hal.config import E2EConfig, RigConfig

SKIP = object()  # what _recv_raw returns for a unit it consumed but that carries nothing (counted)
MAX_RX = 64  # wire units per poll unless the link is told otherwise (rig.e2e.max_rx_frames)


class Malformed(Exception):
    """Raised by a driver's _recv_raw for a unit it consumed but cannot parse (not a bus error)."""


# What each side may send; the other side receives exactly these.
TX_TYPES: dict[str, tuple[type, ...]] = {
    "pc": (CommandFrame, Heartbeat, DspConfig, Inject),
    "dsp": (SensorFrame, Heartbeat, DspStatus, Fault),
}


class WireCodec(Protocol):
    """What a Link needs from its codec (CanCodec and SerialCodec both are one)."""

    stats: dict[str, int]

    def encode(self, msg: Message) -> Any: ...

    def receive(self, unit: Any) -> list[Message]: ...


class Link(Closeable, ABC):
    """A bidirectional, non-blocking message link of one role ('pc' or 'dsp').

    ``poll`` never waits: it returns what has arrived (possibly []); for a blocking wait, use
    ``select()`` on ``fileno()`` where the driver has one. Messages that failed the codec's
    checks never come out of ``poll``; they are counted in ``stats``.
    """

    def __init__(self, codec: WireCodec, role: Role) -> None:
        if role not in TX_TYPES:
            raise ValueError(f"role must be 'pc' or 'dsp', got {role!r}")
        self.codec = codec
        self.role: Role = role
        self._tx_types = TX_TYPES[role]
        self._pending: deque[Message] = deque()
        self._link_stats = {"tx": 0, "rx": 0, "tx_errors": 0, "bus_errors": 0, "malformed": 0}
        self.last_error = ""  # the last transient send or receive failure, for diagnostics
        self.max_rx = MAX_RX
        self._closed = False

    @classmethod
    def from_config(cls, rig_cfg: "RigConfig", role: Role = "pc", cfg: Any = None) -> "Link":
        """Open this driver as configured (hal.drivers.open_link calls this); ``cfg`` is the
        whole Config when the caller has it (the in-process backend simulates its plant)."""
        raise NotImplementedError(f"{cls.__name__} cannot be opened from a RigConfig")

    # -- the public API, shared by every driver ------------------------------------------

    def send(self, msg: Message) -> None:
        """Encode and send one message; a transient driver failure is counted, not raised."""
        if self._closed:
            raise RigError(f"{type(self).__name__} is closed")
        if not isinstance(msg, self._tx_types):
            raise ValueError(f"a {self.role!r} link does not send {type(msg).__name__}")
        unit = self.codec.encode(msg)
        try:
            self._send_raw(unit)
        except (OSError, TimeoutError) as exc:  # a full TX queue or a stalled port: the DSP watchdog covers it
            self._link_stats["tx_errors"] += 1
            self.last_error = str(exc)
            return
        self._link_stats["tx"] += 1

    def poll(self, max_msgs: int = 64, reads: int | None = None) -> list[Message]:
        """Return up to ``max_msgs`` received messages that passed the checks, without waiting.

        Reads at most ``reads`` wire units (default ``max_rx``); a receive that fails is counted in
        ``bus_errors`` (and ends this poll), one the driver cannot parse in ``malformed``.
        """
        if self._closed:
            raise RigError(f"{type(self).__name__} is closed")
        out: list[Message] = []
        pending = self._pending
        if reads is None:
            reads = self.max_rx
        while len(out) < max_msgs:
            if pending:
                out.append(pending.popleft())
                continue
            if reads == 0:
                break
            reads -= 1
            try:
                unit = self._recv_raw()
            except Malformed as exc:
                self._link_stats["malformed"] += 1
                self.last_error = str(exc)
                continue
            except OSError as exc:  # the bus or port failed: counted; persistent, the rig faults (209)
                self._link_stats["bus_errors"] += 1
                self.last_error = str(exc)
                break
            if unit is None:
                break
            if unit is SKIP:
                continue
            msgs = self.codec.receive(unit)
            if msgs:
                pending.extend(msgs)
        self._link_stats["rx"] += len(out)
        return out

    def trouble(self) -> tuple[int, int]:
        """(bus errors, failed sends included; frames refused by the E2E checks) so far. Cheap
        enough for every cycle: the rig judges persistent trouble from their increments."""
        c, s = self.codec.stats, self._link_stats
        return (s["bus_errors"] + s["tx_errors"],
                c.get("crc", 0) + c.get("mac", 0) + c.get("replay", 0) + c.get("gap", 0) + c.get("stale", 0))

    def fileno(self) -> int | None:
        """A file descriptor that becomes readable when data arrives, or None if there is none."""
        return None

    @property
    def stats(self) -> dict[str, int]:
        """Link counters (tx, rx, tx_errors) merged with the codec's (reasons for dropped frames)."""
        return {**self.codec.stats, **self._link_stats}

    def close(self) -> None:
        """Release the bus or port; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._close()

    # -- what a driver implements --------------------------------------------------------

    @abstractmethod
    def _send_raw(self, unit: Any) -> None:
        """Put one encoded wire unit on the link (may raise OSError/TimeoutError if it cannot)."""

    @abstractmethod
    def _recv_raw(self) -> Any | None:
        """One received wire unit, SKIP for one consumed without content, or None if nothing is
        waiting. Never blocks; raises Malformed for an unparsable unit, OSError if the bus failed."""

    @abstractmethod
    def _close(self) -> None:
        """Release the driver's resources (called once)."""


def codec_options(e2e: "E2EConfig") -> dict[str, Any]:
    """The codec's E2E keyword arguments from rig.e2e: the config itself and the key, if any."""
    from hal.protocol.e2e import KeyFileError, load_key

    try:
        key = load_key(e2e.key_file) if e2e.key_file else None
    except KeyFileError as exc:
        raise RigError(str(exc)) from None
    return {"e2e": e2e, "key": key}
