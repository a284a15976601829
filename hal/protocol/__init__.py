"""Wire protocols: the CAN codec (DBC), the serial codec (COBS + CRC-16) and E2E protection."""

from hal.protocol.can_codec import CanCodec, load_db
from hal.protocol.e2e import CounterCheck, crc8, crc16
from hal.protocol.serial_codec import SerialCodec, StreamDecoder

__all__ = ["CanCodec", "CounterCheck", "SerialCodec", "StreamDecoder", "crc8", "crc16", "load_db"]
