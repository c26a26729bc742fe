"""A node client written from docs/firmware_protocol.md alone: it imports nothing of
``firmware_iface`` (framing, message layouts, flags, codes and the calibration formula are
re-read from the document), so the checks in ``run_checks`` test the document as much as the
node. Used by tests/firmware/test_doc_client.py against the CPython model and the MicroPython
firmware. Angles in degrees at the API, 1e-4 rad on the wire.
"""

from __future__ import annotations

import binascii
import math
import struct
import time
from dataclasses import dataclass

import serial
from cobs import cobs

# section 1 and 3 of the document
VERSION = 1
PING, PONG, SET_ANGLES, STATE, CONFIG, HEARTBEAT, ESTOP, ACK, NAK = (
    0x01, 0x02, 0x10, 0x11, 0x20, 0x30, 0x31, 0x40, 0x41)
CONFIGURED, WATCHDOG, ESTOPPED_FLAG, MOVING, TARGET_VALID, POT_FAULT = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20
BAD_CRC, UNKNOWN_TYPE, OUT_OF_RANGE, NOT_CONFIGURED, BAD_LENGTH, BAD_VERSION, ESTOPPED = 1, 2, 3, 4, 5, 6, 7
UNIT_RAD = 1e-4  # angle fields
RATE_UNIT = 1e-3  # rad/s
REPLY_S = 2.0  # a bounded wait for a reply (generous: a loaded machine)


def units(deg: float) -> int:
    return int(round(math.radians(deg) / UNIT_RAD))


def deg(units_: int) -> float:
    return math.degrees(units_ * UNIT_RAD)


def frame(msg_type: int, node: int, body: bytes = b"", version: int = VERSION) -> bytes:
    """COBS(version | type | node | body | CRC-16/CCITT-FALSE little-endian) 0x00."""
    data = bytes((version, msg_type, node)) + body
    return cobs.encode(data + struct.pack("<H", binascii.crc_hqx(data, 0xFFFF))) + b"\x00"


@dataclass(frozen=True)
class Calibration:
    """One channel's CONFIG as section 4 defines it (us, deg, rad/s, ADC counts)."""

    pulse_us: tuple[int, int] = (500, 2500)
    angle_deg: tuple[float, float] = (20.0, 170.0)
    adc: tuple[int, int] = (200, 3900)
    offset_deg: float = 0.0
    rate_rad_s: float = 1.0

    def body(self, seq: int, channel: int) -> bytes:
        return struct.pack("<HBHHhhhHHH", seq, channel, *self.pulse_us, units(self.angle_deg[0]),
                           units(self.angle_deg[1]), units(self.offset_deg), round(self.rate_rad_s / RATE_UNIT),
                           *self.adc)

    def pulse_us_at(self, theta_deg: float) -> float:
        """pulse_us(theta) of section 4."""
        (p0, p1), (a0, a1) = self.pulse_us, self.angle_deg
        return p0 + (theta_deg + self.offset_deg - a0) / (a1 - a0) * (p1 - p0)

    def adc_at(self, pulse_us: float) -> float:
        """The pot reading at a pulse, if this calibration's adc band is the pot's (section 4)."""
        (p0, p1), (c0, c1) = self.pulse_us, self.adc
        return c0 + (pulse_us - p0) / (p1 - p0) * (c1 - c0)

    def theta_deg_at(self, adc: float) -> float:
        """theta(adc) of section 4: the pulse map inverted at the pot's pulse."""
        (p0, p1), (a0, a1), (c0, c1) = self.pulse_us, self.angle_deg, self.adc
        pulse = p0 + (adc - c0) / (c1 - c0) * (p1 - p0)
        return a0 + (pulse - p0) / (p1 - p0) * (a1 - a0) - self.offset_deg


@dataclass(frozen=True)
class Reply:
    msg_type: int
    node: int
    body: bytes


@dataclass(frozen=True)
class NodeState:
    seq: int
    flags: int
    angles_deg: tuple[float, ...]


class DocClient:
    """The host end of one node's line (pyserial URL): raw frames out, decoded frames in."""

    def __init__(self, url: str, node: int, channels: int = 2) -> None:
        self.node = node
        self.channels = channels
        self.port = serial.serial_for_url(url, timeout=0.01)
        self._buf = bytearray()
        self.replies: list[Reply] = []
        self.states: list[NodeState] = []
        self.resend = frame(HEARTBEAT, node)  # what ``state(heartbeat=True)`` sends meanwhile
        self.port.write(b"\x00")  # ends whatever garbage the node's receiver holds

    def close(self) -> None:
        self.port.close()

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def _pump(self) -> None:
        self._buf += self.port.read(4096)
        while (end := self._buf.find(0)) >= 0:
            raw, self._buf = bytes(self._buf[:end]), self._buf[end + 1:]
            if not raw:
                continue
            data = cobs.decode(raw)
            body, crc = data[:-2], struct.unpack("<H", data[-2:])[0]
            assert crc == binascii.crc_hqx(body, 0xFFFF) and body[0] == VERSION, data.hex()
            reply = Reply(body[1], body[2], body[3:])
            if reply.msg_type == STATE:
                seq, flags = struct.unpack_from("<HH", reply.body)
                angles = struct.unpack_from(f"<{self.channels}h", reply.body, 4)
                self.states.append(NodeState(seq, flags, tuple(deg(a) for a in angles)))
            else:
                self.replies.append(reply)

    def reply(self, timeout: float = REPLY_S) -> Reply:
        deadline = time.monotonic() + timeout
        while not self.replies and time.monotonic() < deadline:
            self._pump()
        assert self.replies, "no reply"
        return self.replies.pop(0)

    def request(self, msg_type: int, body: bytes = b"") -> Reply:
        self.send(frame(msg_type, self.node, body))
        return self.reply()

    def state(self, predicate=lambda s: True, timeout: float = REPLY_S, heartbeat: bool = False) -> NodeState:
        """The first STATE from now on that satisfies ``predicate`` (``resend``, a HEARTBEAT by
        default, sent meanwhile if ``heartbeat``)."""
        deadline = time.monotonic() + timeout
        start = len(self.states)
        while time.monotonic() < deadline:
            if heartbeat:
                self.send(self.resend)
            self._pump()
            for s in self.states[start:]:
                if predicate(s):
                    return s
            start = len(self.states)
        raise AssertionError(f"no STATE matching within {timeout} s; last {self.states[-1:]}")


def ack(msg_type: int, seq: int) -> bytes:
    return struct.pack("<BH", msg_type, seq)


def nak(ref_type: int, seq: int, code: int, channel: int = 0xFF) -> bytes:
    return struct.pack("<BHBB", ref_type, seq, code, channel)


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str
    values: tuple[float, ...] = ()  # the measured angles (deg) of the check on reached angles


REACHED_DEG = 0.5  # the check on reached angles (docs/firmware_node.md, "Accuracy")
IN_A_ROW = 5  # STATEs in a row within REACHED_DEG
ARRIVAL_STATES = 50  # STATEs (1 s of the node's time) after MOVING cleared to find them in


def run_checks(c: DocClient, cal: Calibration, target_deg: tuple[float, float] = (100.0, 60.0)) -> list[Check]:
    """The document's statements, checked in order on a freshly booted node (two channels)."""
    out: list[Check] = []

    def check(name: str, ok: bool, detail: object = "", values: tuple[float, ...] = ()) -> None:
        out.append(Check(name, bool(ok), str(detail), values))

    n = c.node
    r = c.request(PING)
    check("PING -> PONG(version, node, channels)", (r.msg_type, r.body) == (PONG, bytes((1, n, 2))), r)
    s = c.state()
    check("boot STATE: WATCHDOG only, seq 0, angles 0", (s.flags, s.seq, s.angles_deg) == (WATCHDOG, 0, (0, 0)), s)
    t = struct.pack("<H2h", 5, units(90), units(90))
    r = c.request(SET_ANGLES, t)
    check("SET_ANGLES unconfigured -> NAK NOT_CONFIGURED ch 0", r.body == nak(SET_ANGLES, 5, NOT_CONFIGURED, 0), r)
    acks = [c.request(CONFIG, cal.body(10 + k, k)).body == ack(CONFIG, 10 + k) for k in range(2)]
    check("CONFIG each channel -> ACK", all(acks), acks)
    bad = Calibration(pulse_us=(2500, 500))
    r = c.request(CONFIG, bad.body(12, 1))
    check("CONFIG pulse_min > pulse_max -> NAK OUT_OF_RANGE", r.body == nak(CONFIG, 12, OUT_OF_RANGE, 1), r)
    r = c.request(SET_ANGLES, struct.pack("<H2h", 13, units(90), units(175)))
    s = c.state()
    check("target above angle_max -> NAK OUT_OF_RANGE ch 1, nothing applied",
          r.body == nak(SET_ANGLES, 13, OUT_OF_RANGE, 1) and s.seq == 0 and not s.flags & TARGET_VALID, (r, s))
    c.send(bytes(range(1, 8)) + b"\x00")  # a COBS frame whose CRC cannot match
    r = c.reply()
    check("corrupt frame -> NAK BAD_CRC (ref 0, seq 0)", (r.msg_type, r.body) == (NAK, nak(0, 0, BAD_CRC)), r)
    c.send(frame(0x77, n, struct.pack("<H", 14)))
    r = c.reply()
    check("unknown type -> NAK UNKNOWN_TYPE (type, seq)", r.body == nak(0x77, 14, UNKNOWN_TYPE), r)
    set77 = struct.pack("<H2h", 77, *(units(a) for a in target_deg))
    r = c.request(SET_ANGLES, set77)
    check("SET_ANGLES seq 77 -> ACK", r.body == ack(SET_ANGLES, 77), r)
    name = f"settles (CONFIGURED|TARGET_VALID) within {REACHED_DEG} deg"
    try:
        # SET_ANGLES 77 re-sent with every STATE read (section 5: the same seq re-applies the same
        # targets), as a host streams its setpoint: a stall of this client on a loaded machine
        # must not let the node's watchdog hold it short of the target
        c.resend = frame(SET_ANGLES, n, set77)
        s = c.state(lambda s: s.seq == 77 and not s.flags & MOVING, timeout=10.0, heartbeat=True)
        # MOVING is the command's (section 5, "Slew"): the servo arrives after its own lag, so
        # the angles are checked on IN_A_ROW STATEs in a row among the next ARRIVAL_STATES
        in_a_row = 0
        for _ in range(ARRIVAL_STATES):
            s = c.state(heartbeat=True)
            err = [a - t for a, t in zip(s.angles_deg, target_deg, strict=True)]
            good = s.flags == CONFIGURED | TARGET_VALID and all(abs(e) <= REACHED_DEG for e in err)
            in_a_row = in_a_row + 1 if good else 0
            if in_a_row == IN_A_ROW:
                break
        check(name, in_a_row == IN_A_ROW, f"flags {s.flags:#x} measured {[round(a, 2) for a in s.angles_deg]} "
              f"deg, error {[round(e, 2) for e in err]} deg", s.angles_deg)
    except AssertionError as exc:
        check(name, False, exc)
    c.resend = frame(HEARTBEAT, n)
    c.send(frame(PING, n))  # the ACKs of the re-sent SET_ANGLES all come before its PONG
    while c.reply().msg_type != PONG:
        pass
    e1 = c.request(ESTOP, struct.pack("<HB", 20, 1))
    refused = c.request(SET_ANGLES, struct.pack("<H2h", 21, units(90), units(90)))
    e0 = c.request(ESTOP, struct.pack("<HB", 22, 0))
    check("ESTOP latches (SET_ANGLES -> NAK ESTOPPED) and releases",
          (e1.body, refused.body, e0.body) == (ack(ESTOP, 20), nak(SET_ANGLES, 21, ESTOPPED), ack(ESTOP, 22)),
          (e1, refused, e0))
    return out
