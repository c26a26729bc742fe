"""Messages of the elbow-controller protocol as frozen dataclasses, with their body encoding.

Each class validates its fields against the wire types at construction (``MessageError``) and
owns ``encode_body`` / ``decode_body``; ``decode_body`` raises ``BodyError`` on bad bodies, which
the codec turns into a counted ``FrameError`` (never an exception out of the decoder).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar, Union

from firmware_iface.errors import MessageError
from firmware_iface.protocol import (
    INT16_MAX,
    INT16_MIN,
    MAX_CHANNELS,
    UINT16_MAX,
    ErrorCode,
    MsgType,
    StatusFlag,
    rad_to_units,
    units_to_rad,
)


class BodyError(Exception):
    """A body that does not decode: ``length`` True for a wrong size, False for a bad value."""

    def __init__(self, message: str, *, length: bool) -> None:
        super().__init__(message)
        self.length = length


def _check(name: str, value: int, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise MessageError(f"{name}={value!r} outside [{lo}, {hi}]")


def _check_angles(name: str, values: tuple[int, ...]) -> None:
    if not isinstance(values, tuple) or not 1 <= len(values) <= MAX_CHANNELS:
        raise MessageError(f"{name} must be a tuple of 1..{MAX_CHANNELS} ints")
    for k, v in enumerate(values):
        _check(f"{name}[{k}]", v, INT16_MIN, INT16_MAX)


def _unpack(fmt: str, body: bytes) -> tuple:
    if len(body) != struct.calcsize(fmt):
        raise BodyError(f"body of {len(body)} bytes, expected {struct.calcsize(fmt)}", length=True)
    return struct.unpack(fmt, body)


def _unpack_angles(body: bytes, head: int) -> tuple[int, ...]:
    n, rest = divmod(len(body) - head, 2)
    if rest or not 1 <= n <= MAX_CHANNELS:
        raise BodyError(f"body of {len(body)} bytes is not {head} + 2 x 1..{MAX_CHANNELS}", length=True)
    return struct.unpack(f"<{n}h", body[head:])


@dataclass(frozen=True)
class Ping:
    """Host -> node: who are you? Answered by PONG."""

    TYPE: ClassVar[MsgType] = MsgType.PING

    def encode_body(self) -> bytes:
        return b""

    @classmethod
    def decode_body(cls, body: bytes) -> "Ping":
        _unpack("<", body)
        return cls()


@dataclass(frozen=True)
class Pong:
    """Node -> host: protocol version, node id and number of servo channels."""

    TYPE: ClassVar[MsgType] = MsgType.PONG
    protocol_version: int
    node_id: int
    channel_count: int

    def __post_init__(self) -> None:
        _check("protocol_version", self.protocol_version, 0, 255)
        _check("node_id", self.node_id, 0, 255)
        _check("channel_count", self.channel_count, 0, 255)

    def encode_body(self) -> bytes:
        return struct.pack("<BBB", self.protocol_version, self.node_id, self.channel_count)

    @classmethod
    def decode_body(cls, body: bytes) -> "Pong":
        return cls(*_unpack("<BBB", body))


@dataclass(frozen=True)
class SetAngles:
    """Host -> node: target angle of every channel, in 1e-4 rad units. ACK/NAK with ``seq``."""

    TYPE: ClassVar[MsgType] = MsgType.SET_ANGLES
    seq: int
    targets: tuple[int, ...]

    def __post_init__(self) -> None:
        _check("seq", self.seq, 0, UINT16_MAX)
        _check_angles("targets", self.targets)

    @classmethod
    def from_rad(cls, seq: int, angles_rad: tuple[float, ...] | list[float]) -> "SetAngles":
        return cls(seq, tuple(rad_to_units(a) for a in angles_rad))

    @property
    def targets_rad(self) -> tuple[float, ...]:
        return tuple(units_to_rad(u) for u in self.targets)

    def encode_body(self) -> bytes:
        return struct.pack(f"<H{len(self.targets)}h", self.seq, *self.targets)

    @classmethod
    def decode_body(cls, body: bytes) -> "SetAngles":
        targets = _unpack_angles(body, 2)
        return cls(struct.unpack_from("<H", body)[0], targets)


@dataclass(frozen=True)
class State:
    """Node -> host, streamed: last applied seq, status flags, measured angle per channel."""

    TYPE: ClassVar[MsgType] = MsgType.STATE
    seq: int
    flags: StatusFlag
    angles: tuple[int, ...]

    def __post_init__(self) -> None:
        _check("seq", self.seq, 0, UINT16_MAX)
        _check("flags", int(self.flags), 0, UINT16_MAX)
        _check_angles("angles", self.angles)
        object.__setattr__(self, "flags", StatusFlag(int(self.flags)))

    @property
    def angles_rad(self) -> tuple[float, ...]:
        return tuple(units_to_rad(u) for u in self.angles)

    def encode_body(self) -> bytes:
        return struct.pack(f"<HH{len(self.angles)}h", self.seq, int(self.flags), *self.angles)

    @classmethod
    def decode_body(cls, body: bytes) -> "State":
        angles = _unpack_angles(body, 4)
        seq, flags = struct.unpack_from("<HH", body)
        return cls(seq, StatusFlag(flags), angles)


_CONFIG_FMT = "<HBHHhhhHHH"


@dataclass(frozen=True)
class Config:
    """Host -> node: calibration of one channel (us, 1e-4 rad, 1e-3 rad/s, ADC counts). ACK/NAK.

    The elbow angle ``angle_min`` maps to ``pulse_min_us`` and ``angle_max`` to ``pulse_max_us``
    (linear, after adding ``offset``); targets outside ``[angle_min, angle_max]`` are refused.
    The potentiometer reads ``adc_min`` at ``pulse_min_us`` and ``adc_max`` at ``pulse_max_us``.
    """

    TYPE: ClassVar[MsgType] = MsgType.CONFIG
    seq: int
    channel: int
    pulse_min_us: int
    pulse_max_us: int
    angle_min: int
    angle_max: int
    offset: int
    rate_limit: int
    adc_min: int
    adc_max: int

    def __post_init__(self) -> None:
        _check("seq", self.seq, 0, UINT16_MAX)
        _check("channel", self.channel, 0, 255)
        for name in ("pulse_min_us", "pulse_max_us", "rate_limit", "adc_min", "adc_max"):
            _check(name, getattr(self, name), 0, UINT16_MAX)
        for name in ("angle_min", "angle_max", "offset"):
            _check(name, getattr(self, name), INT16_MIN, INT16_MAX)

    def encode_body(self) -> bytes:
        return struct.pack(
            _CONFIG_FMT, self.seq, self.channel, self.pulse_min_us, self.pulse_max_us,
            self.angle_min, self.angle_max, self.offset, self.rate_limit, self.adc_min, self.adc_max,
        )

    @classmethod
    def decode_body(cls, body: bytes) -> "Config":
        return cls(*_unpack(_CONFIG_FMT, body))


@dataclass(frozen=True)
class Heartbeat:
    """Host -> node: I am alive (feeds the watchdog). No reply."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT

    def encode_body(self) -> bytes:
        return b""

    @classmethod
    def decode_body(cls, body: bytes) -> "Heartbeat":
        _unpack("<", body)
        return cls()


@dataclass(frozen=True)
class Estop:
    """Host -> node: ``engage`` True latches ESTOP (hold position), False releases it. ACK/NAK."""

    TYPE: ClassVar[MsgType] = MsgType.ESTOP
    seq: int
    engage: bool

    def __post_init__(self) -> None:
        _check("seq", self.seq, 0, UINT16_MAX)
        if not isinstance(self.engage, bool):
            raise MessageError(f"engage={self.engage!r} must be a bool")

    def encode_body(self) -> bytes:
        return struct.pack("<HB", self.seq, int(self.engage))

    @classmethod
    def decode_body(cls, body: bytes) -> "Estop":
        seq, engage = _unpack("<HB", body)
        if engage > 1:
            raise BodyError(f"engage={engage} not 0 or 1", length=False)
        return cls(seq, bool(engage))


@dataclass(frozen=True)
class Ack:
    """Node -> host: the command of type ``ref_type`` with ``seq`` was applied."""

    TYPE: ClassVar[MsgType] = MsgType.ACK
    ref_type: int
    seq: int

    def __post_init__(self) -> None:
        _check("ref_type", self.ref_type, 0, 255)
        _check("seq", self.seq, 0, UINT16_MAX)

    def encode_body(self) -> bytes:
        return struct.pack("<BH", self.ref_type, self.seq)

    @classmethod
    def decode_body(cls, body: bytes) -> "Ack":
        return cls(*_unpack("<BH", body))


@dataclass(frozen=True)
class Nak:
    """Node -> host: the command was NOT applied, with a code and the channel concerned."""

    TYPE: ClassVar[MsgType] = MsgType.NAK
    ref_type: int
    seq: int
    code: ErrorCode
    channel: int

    def __post_init__(self) -> None:
        _check("ref_type", self.ref_type, 0, 255)
        _check("seq", self.seq, 0, UINT16_MAX)
        _check("channel", self.channel, 0, 255)
        try:
            object.__setattr__(self, "code", ErrorCode(self.code))
        except ValueError:
            raise MessageError(f"code={self.code!r} is not an ErrorCode") from None

    def encode_body(self) -> bytes:
        return struct.pack("<BHBB", self.ref_type, self.seq, int(self.code), self.channel)

    @classmethod
    def decode_body(cls, body: bytes) -> "Nak":
        ref_type, seq, code, channel = _unpack("<BHBB", body)
        if code not in ErrorCode._value2member_map_:
            raise BodyError(f"unknown error code {code}", length=False)
        return cls(ref_type, seq, ErrorCode(code), channel)


Message = Union[Ping, Pong, SetAngles, State, Config, Heartbeat, Estop, Ack, Nak]

MESSAGE_TYPES = MappingProxyType(
    {cls.TYPE: cls for cls in (Ping, Pong, SetAngles, State, Config, Heartbeat, Estop, Ack, Nak)}
)


@dataclass(frozen=True)
class Packet:
    """One message with the node it is for (host -> node) or from (node -> host)."""

    node: int
    message: Message

    def __post_init__(self) -> None:
        _check("node", self.node, 0, 255)
