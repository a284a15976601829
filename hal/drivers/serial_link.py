"""SerialLink: the protocol on a UART, USB-serial, pty or loop:// port (pyserial serial_for_url).

Non-blocking both ways: reads take what ``in_waiting`` reports; writes go out only as far as
the port accepts them now, the rest waits in a small backlog (a peer that stops reading makes
sends fail with a count, never stalls the loop).
"""

from __future__ import annotations

import select

import serial

from hal.config import E2EConfig, RigConfig, SerialConfig
from hal.link import Link, Role, codec_options
from hal.protocol.can_codec import DBC_BASE_ID
from hal.protocol.serial_codec import SerialCodec
from pneuservo.errors import RigError

_MAX_BACKLOG = 4096  # bytes: about 0.1 s of a 1 kHz stream
_MAX_READ = 1024  # bytes per read: about 25 frames; a poll reads max_rx of these at most


class SerialLink(Link):
    seq_modulo = 1 << 32  # Seq of SensorFrame and CommandFrame on the wire

    def __init__(self, cfg: SerialConfig, role: Role = "pc", base_id: int = DBC_BASE_ID, node_id: int = 0,
                 e2e: E2EConfig | None = None) -> None:
        e2e = e2e or E2EConfig()
        codec = SerialCodec(base_id, node_id, role, **codec_options(e2e))
        try:
            port = serial.serial_for_url(cfg.url, baudrate=cfg.baudrate, timeout=0)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise RigError(f"rig.serial.url: cannot open {cfg.url!r}: {exc}") from exc
        self._port = port
        try:
            self._fd: int | None = port.fileno()
        except (AttributeError, OSError, ValueError, serial.SerialException):
            self._fd = None  # loop:// and other URL handlers have no descriptor
        if self._fd is not None:
            port.write_timeout = 0  # return after what the port takes now (loop:// would refuse 0)
        self._backlog = b""
        super().__init__(codec, role)
        self.max_rx = e2e.max_rx_frames

    @classmethod
    def from_config(cls, rig_cfg: RigConfig, role: Role = "pc", cfg: object = None) -> "SerialLink":
        # The frames inside are the CAN protocol's, with the same IDs.
        return cls(rig_cfg.serial, role, rig_cfg.can.base_id, rig_cfg.can.node_id, rig_cfg.e2e)

    def _send_raw(self, unit: bytes) -> None:
        data = self._backlog + unit
        if self._fd is not None and not select.select([], [self._fd], [], 0)[1]:
            n = 0  # pyserial would spin on EAGAIN: do not even try
        else:
            try:
                n = self._port.write(data) or 0
            except serial.SerialException as exc:
                raise OSError(str(exc)) from exc
        self._backlog = data[n:]
        if len(self._backlog) > _MAX_BACKLOG:
            self._backlog = b""  # the receiver resynchronises on the next delimiter
            raise OSError(f"serial TX backlog over {_MAX_BACKLOG} bytes: the peer is not reading")

    def _recv_raw(self) -> bytes | None:
        try:
            n = self._port.in_waiting
            return self._port.read(min(n, _MAX_READ)) if n else None
        except (serial.SerialException, OSError) as exc:  # a bus error for hal.link: counted
            raise OSError(f"serial port {self._port.name!r} failed: {exc}") from exc

    def fileno(self) -> int | None:
        return self._fd

    def _close(self) -> None:
        self._port.close()
