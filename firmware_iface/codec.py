"""Pure codec: packets to wire bytes and an incremental, resynchronising stream decoder.

Wire frame: ``COBS(version | type | node | body | crc16_le) 0x00`` where the CRC is
CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF; ``binascii.crc_hqx``) over ``version..body``.
The decoder never raises on arbitrary bytes: bad frames come out as ``FrameError`` events and
are counted in ``StreamDecoder.stats``.
"""

from __future__ import annotations

import binascii
import enum
import struct
from dataclasses import dataclass, field

from cobs import cobs

from firmware_iface.messages import MESSAGE_TYPES, BodyError, Packet
from firmware_iface.protocol import (
    CRC_SIZE,
    HEADER_SIZE,
    MAX_FRAME,
    MAX_WIRE_FRAME,
    PROTOCOL_VERSION,
    ErrorCode,
    MsgType,
)

DELIMITER = b"\x00"


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, 0xFFFF)


class FrameErrorKind(enum.Enum):
    """Why a delimited frame was dropped."""

    OVERSIZE = "oversize"  # more than MAX_WIRE_FRAME bytes before a delimiter
    COBS = "cobs"  # not valid COBS
    TOO_SHORT = "too_short"  # shorter than header + CRC
    CRC = "crc"  # CRC mismatch
    BAD_VERSION = "bad_version"  # CRC fine, unknown protocol version
    UNKNOWN_TYPE = "unknown_type"  # CRC fine, unknown message type
    BAD_LENGTH = "bad_length"  # CRC fine, body size wrong for the type
    BAD_FIELD = "bad_field"  # CRC fine, a field value not allowed by the type

    @property
    def nak_code(self) -> ErrorCode:
        """The NAK code a node answers with."""
        return _NAK_CODES[self]

    @property
    def trusted_header(self) -> bool:
        """True when the CRC passed, so ``msg_type`` and ``node`` of the error are real."""
        return self in _TRUSTED


_NAK_CODES = {
    FrameErrorKind.OVERSIZE: ErrorCode.BAD_CRC,
    FrameErrorKind.COBS: ErrorCode.BAD_CRC,
    FrameErrorKind.TOO_SHORT: ErrorCode.BAD_CRC,
    FrameErrorKind.CRC: ErrorCode.BAD_CRC,
    FrameErrorKind.BAD_VERSION: ErrorCode.BAD_VERSION,
    FrameErrorKind.UNKNOWN_TYPE: ErrorCode.UNKNOWN_TYPE,
    FrameErrorKind.BAD_LENGTH: ErrorCode.BAD_LENGTH,
    FrameErrorKind.BAD_FIELD: ErrorCode.OUT_OF_RANGE,
}
_TRUSTED = frozenset(
    {FrameErrorKind.BAD_VERSION, FrameErrorKind.UNKNOWN_TYPE, FrameErrorKind.BAD_LENGTH,
     FrameErrorKind.BAD_FIELD}
)


@dataclass(frozen=True)
class FrameError:
    """A dropped frame. ``msg_type``/``node`` are set only when the CRC passed."""

    kind: FrameErrorKind
    msg_type: int | None = None
    node: int | None = None
    seq: int | None = None  # the first two body bytes when the CRC passed and they exist


@dataclass
class DecoderStats:
    """Counters of one decoder (frames decoded, errors by kind, bytes fed)."""

    frames: int = 0
    bytes: int = 0
    errors: dict[FrameErrorKind, int] = field(default_factory=lambda: {k: 0 for k in FrameErrorKind})

    @property
    def error_count(self) -> int:
        return sum(self.errors.values())


def encode_payload(packet: Packet) -> bytes:
    """Header + body of a packet (what the CRC covers)."""
    msg = packet.message
    payload = bytes((PROTOCOL_VERSION, int(msg.TYPE), packet.node)) + msg.encode_body()
    if len(payload) + CRC_SIZE > MAX_FRAME:
        raise ValueError(f"frame of {len(payload) + CRC_SIZE} bytes exceeds MAX_FRAME={MAX_FRAME}")
    return payload


def encode_frame(payload: bytes) -> bytes:
    """Wire bytes of one payload: COBS(payload + crc16 little-endian) + 0x00."""
    return cobs.encode(payload + struct.pack("<H", crc16(payload))) + DELIMITER


def encode_packet(packet: Packet) -> bytes:
    """Wire bytes of one packet, delimiter included."""
    return encode_frame(encode_payload(packet))


def decode_frame(encoded: bytes) -> Packet | FrameError:
    """Decode one frame without its delimiter (``encoded`` holds no 0x00). Never raises."""
    if len(encoded) > MAX_WIRE_FRAME - 1:
        return FrameError(FrameErrorKind.OVERSIZE)
    try:
        raw = cobs.decode(encoded)
    except cobs.DecodeError:
        return FrameError(FrameErrorKind.COBS)
    if len(raw) < HEADER_SIZE + CRC_SIZE:
        return FrameError(FrameErrorKind.TOO_SHORT)
    payload = raw[:-CRC_SIZE]
    if crc16(payload) != raw[-2] | (raw[-1] << 8):
        return FrameError(FrameErrorKind.CRC)
    return decode_payload(payload)


def decode_payload(payload: bytes) -> Packet | FrameError:
    """Decode header + body whose CRC already passed. Never raises."""
    version, msg_type, node = payload[0], payload[1], payload[2]
    body = payload[HEADER_SIZE:]
    seq = body[0] | (body[1] << 8) if len(body) >= 2 else None
    if version != PROTOCOL_VERSION:
        return FrameError(FrameErrorKind.BAD_VERSION, msg_type, node, seq)
    try:
        cls = MESSAGE_TYPES[MsgType(msg_type)]
    except (ValueError, KeyError):
        return FrameError(FrameErrorKind.UNKNOWN_TYPE, msg_type, node, seq)
    try:
        return Packet(node, cls.decode_body(body))
    except BodyError as exc:
        kind = FrameErrorKind.BAD_LENGTH if exc.length else FrameErrorKind.BAD_FIELD
        return FrameError(kind, msg_type, node, seq)


class StreamDecoder:
    """Incremental decoder: feed any chunks of the byte stream, get packets and errors back.

    Bytes are collected up to the next 0x00; a run longer than ``MAX_WIRE_FRAME`` is dropped as
    one OVERSIZE error and the decoder skips to the next delimiter (resynchronisation). Empty
    frames (consecutive delimiters) are ignored: a sender may emit 0x00 to flush the line.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._skipping = False
        self.stats = DecoderStats()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Packet | FrameError]:
        data = bytes(data)
        self.stats.bytes += len(data)
        out: list[Packet | FrameError] = []
        limit = MAX_WIRE_FRAME - 1
        pieces = data.split(DELIMITER)
        tail = pieces.pop()  # bytes after the last delimiter (all of data if there is none)
        for k, piece in enumerate(pieces):
            if k == 0 and (self._buf or self._skipping):  # completes the buffered frame
                skipping, self._skipping = self._skipping, False
                if skipping:
                    self._buf.clear()
                    continue
                self._buf += piece
                piece = bytes(self._buf)
                self._buf.clear()
            if len(piece) > limit:
                self._emit(FrameError(FrameErrorKind.OVERSIZE), out)
            elif piece:
                self._emit(decode_frame(piece), out)
        if tail and not self._skipping:
            if len(self._buf) + len(tail) > limit:
                self._buf.clear()
                self._skipping = True
                self._emit(FrameError(FrameErrorKind.OVERSIZE), out)
            else:
                self._buf += tail
        return out

    def _emit(self, item: Packet | FrameError, out: list) -> None:
        if isinstance(item, FrameError):
            self.stats.errors[item.kind] += 1
        else:
            self.stats.frames += 1
        out.append(item)
