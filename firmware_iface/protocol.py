"""Constants of the elbow-controller wire protocol (``docs/firmware_protocol.md``).

Angles travel as signed 16-bit fixed point in ``ANGLE_UNIT_RAD`` (1e-4 rad), rates as unsigned
16-bit in ``RATE_UNIT_RAD_S`` (1e-3 rad/s); everything is little-endian.
"""

from __future__ import annotations

import enum

PROTOCOL_VERSION = 1
MAX_CHANNELS = 8  # channels one node may have (the ESP32-C3 reference firmware has 2)
BROADCAST_NODE = 0xFF  # destination "every node on this line" (host -> node only)
HEADER_SIZE = 3  # version, type, node
CRC_SIZE = 2
MAX_FRAME = 64  # bytes of a decoded frame: header + body + CRC
MAX_WIRE_FRAME = MAX_FRAME + 2  # COBS overhead (1 byte per 254) + the 0x00 delimiter
ANGLE_UNIT_RAD = 1e-4  # rad per count of an angle field (int16: +-3.2767 rad)
RATE_UNIT_RAD_S = 1e-3  # rad/s per count of a rate field (uint16)
NO_CHANNEL = 0xFF  # NAK ``channel`` when the error is not about one channel
INT16_MIN, INT16_MAX = -0x8000, 0x7FFF
UINT16_MAX = 0xFFFF

# Timing of the reference firmware (and the emulator), seconds.
STATE_PERIOD_S = 0.02  # STATE is streamed at 50 Hz
WATCHDOG_S = 0.5  # hold and flag when no HEARTBEAT / SET_ANGLES for this long


class MsgType(enum.IntEnum):
    """Message type byte."""

    PING = 0x01  # host -> node
    PONG = 0x02  # node -> host
    SET_ANGLES = 0x10  # host -> node, ACK/NAK
    STATE = 0x11  # node -> host, streamed
    CONFIG = 0x20  # host -> node, ACK/NAK
    HEARTBEAT = 0x30  # host -> node, no reply
    ESTOP = 0x31  # host -> node, ACK/NAK
    ACK = 0x40  # node -> host
    NAK = 0x41  # node -> host


class ErrorCode(enum.IntEnum):
    """NAK error codes."""

    BAD_CRC = 1  # frame corrupt (COBS, CRC, oversize, too short); nothing in it is trusted
    UNKNOWN_TYPE = 2
    OUT_OF_RANGE = 3  # a value outside its limits; ``channel`` names which
    NOT_CONFIGURED = 4  # SET_ANGLES before every channel got a CONFIG
    BAD_LENGTH = 5  # body length wrong for the type (or channel count mismatch)
    BAD_VERSION = 6
    ESTOPPED = 7  # SET_ANGLES while ESTOP is latched


class StatusFlag(enum.IntFlag):
    """STATE ``flags`` bits."""

    NONE = 0
    CONFIGURED = 0x0001  # every channel has a calibration
    WATCHDOG = 0x0002  # host silent > WATCHDOG_S: holding position
    ESTOP = 0x0004  # ESTOP latched: holding position, SET_ANGLES refused
    MOVING = 0x0008  # at least one channel is still slewing to its target
    TARGET_VALID = 0x0010  # a SET_ANGLES has been applied; ``seq`` is meaningful
    POT_FAULT = 0x0020  # a potentiometer reads outside its calibrated band


def rad_to_units(angle_rad: float) -> int:
    """Angle (rad) to protocol units, rounded to nearest; may be outside int16 (caller checks)."""
    return int(round(angle_rad / ANGLE_UNIT_RAD))


def units_to_rad(units: int) -> float:
    """Protocol angle units to rad."""
    return units * ANGLE_UNIT_RAD
