"""CanLink: the protocol on any python-can bus (socketcan, virtual, udp_multicast, adapters).

Reads with ``bus.recv(timeout=0)`` from the caller's loop, no Notifier thread, so the 1 kHz
loop owns its process. On udp_multicast, where each frame is one datagram on the bus's own
socket, the link reads that socket itself once ``select.poll`` says a datagram waits and
unpacks it as python-can's own ``unpack_message`` does, its data checked to be bytes first
(_recv_datagram): python-can's recv around it (select again, recvmsg with a kernel timestamp
nobody here reads, the receive wrapper's time and filter and log calls) cost half as much again (warm 7.3 against 4.7 us a datagram,
benchmarks/hal_cost.py). Sends go through ``bus.send`` with one reused can.Message per ID
(python-can packs it in the call): no Message is built per frame; a CAN log
(rig.can.log_file) gets a message of its own.

Only the other side's IDs are received: by the bus's own filters where the driver filters in
the kernel or the adapter (socketcan, ...), on udp_multicast by a BPF socket filter
(hal.drivers.udp_filter: every bus there hears its own frames), here otherwise.
python-can's software filtering is not used: its ``recv(0)`` returns None on a frame it
filtered out even when more frames wait behind it, so each own frame would end a poll early.
Own frames heard back (where no kernel filter drops them) are counted as ``echo``, any other
frame that is not ours as ``unknown_id``.

The protocol's frames are CAN FD (32 bytes, hal.protocol.can_codec): the bus is opened with
``fd=True``. A receive that fails is an OSError for hal.link (a bus error); a unit python-can
cannot unpack (a udp_multicast datagram that is not msgpack) is Malformed.
"""

from __future__ import annotations

import os
import select
import socket
import time

import can
import msgpack

from hal.config import CanConfig, E2EConfig, RigConfig
from hal.link import SKIP, Link, Malformed, Role, codec_options
from hal.drivers import udp_filter
from hal.protocol.can_codec import CanCodec
from pneuservo.errors import RigError

class CanLink(Link):
    seq_modulo = 1 << 32  # Seq of SensorFrame and CommandFrame on the wire

    def __init__(self, cfg: CanConfig, role: Role = "pc", e2e: E2EConfig | None = None,
                 kernel_filter: bool = True) -> None:
        e2e = e2e or E2EConfig()
        codec = CanCodec(cfg.base_id, cfg.node_id, role, **codec_options(e2e))
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in codec.rx_ids()]
        try:
            bus = can.Bus(interface=cfg.interface, channel=cfg.channel, can_filters=filters,
                          **{"fd": True, **cfg.options})
        except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
            raise RigError(f"rig.can: cannot open {cfg.interface} bus {cfg.channel!r}: {exc}") from exc
        self._bus = bus
        self._rx_ids = frozenset(codec.rx_ids())
        # A driver that filters in hardware overrides _apply_filters (python-can 4.x).
        self._soft_filter = type(bus)._apply_filters is can.BusABC._apply_filters
        if self._soft_filter:
            bus.set_filters(None)
        # udp_multicast is a plain UDP socket, one datagram a frame: the kernel drops the IDs we do
        # not receive (our own echoes above all, hal.drivers.udp_filter), and a poll of the socket
        # answers "nothing waiting" without python-can's recv (select, time(), filters) around it.
        self._ready: select.poll | None = None
        self.kernel_filter = False
        if cfg.interface == "udp_multicast":
            if kernel_filter:  # False: every frame to Python, as before (tests, benchmarks/hal_cost.py's A/B)
                try:
                    udp_filter.attach(bus.fileno(), codec.rx_ids())
                    self.kernel_filter = True
                except OSError:
                    pass  # filtered here, as on any other software-filtered bus
            self._ready = select.poll()
            self._ready.register(bus.fileno(), select.POLLIN)
            # the bus's socket under a descriptor of our own (closed with the link), read directly
            self._sock = socket.socket(fileno=os.dup(bus.fileno()))
            self._max_datagram = getattr(getattr(bus, "_multicast", None), "max_buffer", 4096)
        self._logger: can.Listener | None = None
        if cfg.log_file:
            try:
                self._logger = can.Logger(cfg.log_file)
            except (OSError, ValueError) as exc:
                bus.shutdown()
                raise RigError(f"rig.can.log_file: cannot record to {cfg.log_file!r}: {exc}") from exc
        self.channel = cfg.channel
        self._tx_ids = frozenset(e.arb_id for e in codec.entries.values()) - frozenset(codec.rx_ids())
        self._recent: dict[bytes, None] = {}  # CRCs of the frames sent lately: what an echo must match
        self._tx_msgs: dict[int, can.Message] = {}  # one per ID, reused for every send
        super().__init__(codec, role)
        self.max_rx = e2e.max_rx_frames
        self._link_stats["echo"] = 0

    @classmethod
    def from_config(cls, rig_cfg: RigConfig, role: Role = "pc", cfg: object = None) -> "CanLink":
        return cls(rig_cfg.can, role, rig_cfg.e2e)

    def _send_raw(self, unit: tuple[int, bytes]) -> None:
        msg = self._tx_msgs.get(unit[0]) if self._logger is None else None
        if msg is None:
            msg = can.Message(arbitration_id=unit[0], data=unit[1], is_extended_id=False, is_fd=True,
                              bitrate_switch=True, channel=self.channel)
            if self._logger is None:
                self._tx_msgs[unit[0]] = msg
        else:
            msg.data = unit[1]  # bytes of the right length (32): dlc stays
        try:
            self._bus.send(msg, timeout=0)
        except can.CanError as exc:
            raise OSError(str(exc)) from exc
        if not self.kernel_filter:  # with it, our echoes never come back to be told apart
            recent = self._recent
            recent[unit[1][:4]] = None
            if len(recent) > 256:
                del recent[next(iter(recent))]
        if self._logger is not None:
            msg.timestamp = time.time()
            msg.is_rx = False
            self._logger(msg)

    def _recv_raw(self) -> tuple[int, bytes] | object | None:
        if self._ready is not None:
            if not self._ready.poll(0):
                return None
            return self._recv_datagram()
        try:
            msg = self._bus.recv(timeout=0)
        except can.CanError as exc:
            cause = exc.__cause__
            if cause is None or isinstance(cause, OSError):
                raise OSError(f"{self.channel}: {exc}") from exc
            raise Malformed(f"{self.channel}: {exc}: {type(cause).__name__}") from exc  # e.g. not msgpack
        except (ValueError, TypeError) as exc:  # a driver that parses the frame itself
            raise Malformed(f"{self.channel}: {exc}") from exc
        return None if msg is None else self._accept(msg)

    def _recv_datagram(self) -> tuple[int, bytes] | object | None:
        """One udp_multicast datagram from the bus's socket, unpacked as python-can does."""
        try:
            data = self._sock.recv(self._max_datagram, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        # python-can's unpack_message, with the one check it lacks: Message(data=n) for a number n
        # is bytearray(n), so a 200-byte datagram could make us allocate (and, mlocked, lock)
        # gigabytes in the cycle; pack_message only ever sends the data as msgpack bin (bytes).
        try:
            fields = msgpack.unpackb(data, raw=False)
            if type(fields) is not dict or type(fields.get("data")) is not bytes:
                raise TypeError("not python-can's frame: data must be msgpack bin")
            msg = can.Message(check=True, **fields)
        except Exception as exc:  # noqa: BLE001 - python-can's own recv wraps any of them alike
            raise Malformed(f"{self.channel}: could not unpack received message: {type(exc).__name__}") from exc
        if self._logger is not None:
            msg.timestamp = time.time()  # the receive time, as python-can's recv stamps it
        return self._accept(msg)

    def _accept(self, msg: can.Message) -> tuple[int, bytes] | object:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.arbitration_id not in self._rx_ids:
            if msg.arbitration_id in self._tx_ids and not msg.is_extended_id:
                if self._recent.pop(bytes(msg.data[:4]), 1) is None:
                    self._link_stats["echo"] += 1  # udp_multicast loops our own frames back: expected
                else:  # our ID, not our frame: someone else sends as us
                    self.codec.stats["wrong_direction"] += 1
            else:
                self.codec.stats["unknown_id"] += 1  # a foreign frame got this far: count it
            return SKIP
        if self._logger is not None:
            self._logger(msg)
        return msg.arbitration_id, msg.data

    def fileno(self) -> int | None:
        try:
            fd = self._bus.fileno()
        except NotImplementedError:
            return None
        return fd if fd >= 0 else None

    def _close(self) -> None:
        if self._ready is not None:
            self._sock.close()
        try:
            self._bus.shutdown()
        finally:
            if self._logger is not None:
                self._logger.stop()
