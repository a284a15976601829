"""The link between the PC and the DSP: one base class, drivers that only move wire units.

Following python-can's BusABC, the public ``send``/``poll`` live here and do the shared work
(direction check, encoding, decoding, end-to-end checks through the codec, statistics, the
open/closed lifecycle); a driver implements only ``_send_raw``, ``_recv_raw`` and ``_close``.
A wire unit is whatever the driver's codec speaks: an (arbitration_id, data) pair for CAN,
a chunk of bytes for a serial stream.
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
    from hal.config import RigConfig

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
        self._link_stats = {"tx": 0, "rx": 0, "tx_errors": 0}
        self.last_error = ""  # the last transient send failure, for diagnostics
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

    def poll(self, max_msgs: int = 64) -> list[Message]:
        """Return up to ``max_msgs`` received messages that passed the checks, without waiting."""
        if self._closed:
            raise RigError(f"{type(self).__name__} is closed")
        out: list[Message] = []
        pending = self._pending
        # Bounded so that a flood of garbage cannot hold the control loop here.
        reads = 4 * max_msgs + 16
        while len(out) < max_msgs:
            if pending:
                out.append(pending.popleft())
                continue
            if reads == 0:
                break
            reads -= 1
            unit = self._recv_raw()
            if unit is None:
                break
            msgs = self.codec.receive(unit)
            if msgs:
                pending.extend(msgs)
        self._link_stats["rx"] += len(out)
        return out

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
        """One received wire unit, or None if nothing is waiting. Never blocks."""

    @abstractmethod
    def _close(self) -> None:
        """Release the driver's resources (called once)."""
