"""Protocol constants and message checks (docs/firmware_protocol.md, sections 1-3).

``check_body`` classifies a frame whose CRC passed exactly as the host codec does: 0 when it
is a well-formed message, otherwise the decoder error (``E_*``) it counts as.
"""

from micropython import const

VERSION = const(1)
BROADCAST = const(0xFF)
NO_CHANNEL = const(0xFF)
HEADER = const(3)
MAX_FRAME = const(64)  # decoded bytes: header + body + CRC
MAX_WIRE = const(66)  # COBS overhead + delimiter
MAX_CHANNELS = const(8)

T_PING = const(0x01)
T_PONG = const(0x02)
T_SET_ANGLES = const(0x10)
T_STATE = const(0x11)
T_CONFIG = const(0x20)
T_HEARTBEAT = const(0x30)
T_ESTOP = const(0x31)
T_ACK = const(0x40)
T_NAK = const(0x41)

# NAK codes
BAD_CRC = const(1)
UNKNOWN_TYPE = const(2)
OUT_OF_RANGE = const(3)
NOT_CONFIGURED = const(4)
BAD_LENGTH = const(5)
BAD_VERSION = const(6)
ESTOPPED = const(7)

# STATE flags
F_CONFIGURED = const(0x0001)
F_WATCHDOG = const(0x0002)
F_ESTOP = const(0x0004)
F_MOVING = const(0x0008)
F_TARGET_VALID = const(0x0010)
F_POT_FAULT = const(0x0020)

# Decoder errors (the host's FrameErrorKind); the first four are untrusted (answered BAD_CRC).
E_OVERSIZE = const(1)
E_COBS = const(2)
E_TOO_SHORT = const(3)
E_CRC = const(4)
E_BAD_VERSION = const(5)
E_UNKNOWN_TYPE = const(6)
E_BAD_LENGTH = const(7)
E_BAD_FIELD = const(8)

CONFIG_BODY = const(19)


def nak_code(err):
    """The NAK code a node answers a decoder error with."""
    if err <= E_CRC:
        return BAD_CRC
    if err == E_BAD_VERSION:
        return BAD_VERSION
    if err == E_UNKNOWN_TYPE:
        return UNKNOWN_TYPE
    if err == E_BAD_LENGTH:
        return BAD_LENGTH
    return OUT_OF_RANGE


def _angles_ok(body_len, head):
    n = body_len - head
    return n >= 2 and n <= 2 * MAX_CHANNELS and not n & 1


def check_body(frame, n):
    """Error (``E_*``) of a CRC-checked frame ``frame[:n]`` (CRC excluded), or 0 if well-formed."""
    if frame[0] != VERSION:
        return E_BAD_VERSION
    t = frame[1]
    blen = n - HEADER
    if t == T_PING or t == T_HEARTBEAT:
        ok = blen == 0
    elif t == T_SET_ANGLES:
        ok = _angles_ok(blen, 2)
    elif t == T_CONFIG:
        ok = blen == CONFIG_BODY
    elif t == T_ESTOP:
        if blen != 3:
            return E_BAD_LENGTH
        return E_BAD_FIELD if frame[HEADER + 2] > 1 else 0
    elif t == T_PONG or t == T_ACK:
        ok = blen == 3
    elif t == T_STATE:
        ok = _angles_ok(blen, 4)
    elif t == T_NAK:
        if blen != 5:
            return E_BAD_LENGTH
        code = frame[HEADER + 3]
        return E_BAD_FIELD if code < BAD_CRC or code > ESTOPPED else 0
    else:
        return E_UNKNOWN_TYPE
    return 0 if ok else E_BAD_LENGTH


def u16(buf, k):
    """Little-endian unsigned 16-bit at ``buf[k]``."""
    return buf[k] | (buf[k + 1] << 8)


def i16(buf, k):
    """Little-endian signed 16-bit at ``buf[k]``."""
    v = buf[k] | (buf[k + 1] << 8)
    return v - 0x10000 if v & 0x8000 else v


def put16(buf, k, v):
    """Store ``v`` (signed or unsigned 16-bit) little-endian at ``buf[k]``."""
    buf[k] = v & 0xFF
    buf[k + 1] = (v >> 8) & 0xFF
