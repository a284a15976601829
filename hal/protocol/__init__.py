"""Wire protocols of the PC <-> DSP link: CAN (DBC) and serial (COBS), with E2E protection."""

from hal.protocol.can_codec import CanCodec, load_db
from hal.protocol.e2e import Freshness, crc16, crc32_e2e
from hal.protocol.serial_codec import SerialCodec, StreamDecoder

__all__ = ["CanCodec", "Freshness", "SerialCodec", "StreamDecoder", "crc16", "crc32_e2e", "load_db"]
