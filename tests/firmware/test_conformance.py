"""Protocol conformance on the wire, one suite for both nodes: the CPython model
(``SocketEmulator``) and the reference firmware under the real MicroPython interpreter
(``MicroPythonEmulator``, bridged and direct line), each on a loopback TCP line opened with real
pyserial. Raw frames
from the host codec go in; replies are decoded with the host codec (docs/firmware_protocol.md)."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import pytest
import serial

from firmware_iface.board_physics import BoardPhysics
from firmware_iface.codec import StreamDecoder, encode_frame, encode_packet
from firmware_iface.emulator import SocketEmulator
from firmware_iface.firmware_model import FirmwareNode
from firmware_iface.messages import (
    Ack,
    Config,
    Estop,
    Heartbeat,
    Nak,
    Packet,
    Ping,
    Pong,
    SetAngles,
    State,
)
from firmware_iface.micropython_emulator import MicroPythonEmulator
from firmware_iface.protocol import NO_CHANNEL, ErrorCode, MsgType, StatusFlag
from firmware_iface.testing import default_calibrations

pytestmark = pytest.mark.timeout(60)
NODE = 4
CAL = default_calibrations(2, rate_limit_rad_s=1.0, node=NODE)
REPLY_S = 2.0  # bounded wait for a reply (generous: a loaded machine)
START_S = 20.0  # bounded wait for the firmware's first STATE (starts of 5.7 and 10 s seen at load 25-48)
ACCURACY_DEG = 0.5  # a calibrated node's settled STATE angles, model and firmware (docs/firmware_node.md)
SETTLED_STATES = 10  # STATEs in a row checked once the servo arrived
ARRIVAL_STATES = 60  # STATEs (1.2 s of the node's time) after MOVING cleared for that to happen


class Wire:
    """The host end of the line: send raw frames, read replies (STATE kept apart)."""

    def __init__(self, url: str) -> None:
        self.port = serial.serial_for_url(url, timeout=0.01)
        self.decoder = StreamDecoder()
        self.replies: list = []
        self.states: list[tuple[float, State]] = []
        self.port.write(b"\x00")

    def close(self) -> None:
        self.port.close()

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def _pump(self) -> None:
        data = self.port.read(4096)
        now = time.monotonic()
        for item in self.decoder.feed(data):
            if isinstance(item, Packet) and isinstance(item.message, State):
                self.states.append((now, item.message))
            else:
                self.replies.append(item)

    def reply(self, timeout: float = REPLY_S):
        deadline = time.monotonic() + timeout
        while not self.replies and time.monotonic() < deadline:
            self._pump()
        assert self.replies, "no reply"
        return self.replies.pop(0)

    def request(self, packet: Packet):
        self.send(encode_packet(packet))
        return self.reply()

    def nothing_before_pong(self) -> None:
        """Nothing was answered to what was sent before: the next reply is a PING's PONG."""
        assert self.request(Packet(NODE, Ping())) == Packet(NODE, Pong(1, NODE, 2))

    def state(self, predicate=lambda s: True, timeout: float = REPLY_S) -> State:
        deadline = time.monotonic() + timeout
        start = len(self.states)
        while time.monotonic() < deadline:
            self._pump()
            for _, s in self.states[start:]:
                if predicate(s):
                    return s
            start = len(self.states)
        raise AssertionError(f"no STATE matching; last {self.states[-1:]}")


NODES = ["model", "micropython", "micropython-direct", "micropython-usb"]
TIMED = ["model", "micropython", "micropython-direct"]  # the seconds-long tests: the line does not matter


@pytest.fixture(params=NODES)
def node(request):
    """The model; the firmware on its UART (bridged, or the host connected to the firmware
    process itself); the firmware on its USB line (``UsbLine``: sys.stdin/stdout, byte by byte)."""
    if request.param == "model":
        emu = SocketEmulator(FirmwareNode(NODE, 2, seed=1)).start()
    else:
        emu = MicroPythonEmulator(FirmwareNode(NODE, 2), direct=request.param.endswith("direct"),
                                  line="usb" if request.param.endswith("usb") else "uart",
                                  start_timeout_s=START_S).start()
    yield emu
    emu.stop()


@pytest.fixture
def wire(node):
    w = Wire(node.path)
    yield w
    w.close()


def configure(wire: Wire) -> None:
    for ch in range(2):
        assert wire.request(Packet(NODE, CAL[ch].to_config(ch, 100 + ch))) == Packet(
            NODE, Ack(int(MsgType.CONFIG), 100 + ch))


def nak(wire: Wire, packet: Packet) -> Nak:
    reply = wire.request(packet)
    assert isinstance(reply, Packet) and isinstance(reply.message, Nak), reply
    return reply.message


def test_ping_broadcast_and_other_nodes(wire) -> None:
    assert wire.request(Packet(NODE, Ping())) == Packet(NODE, Pong(1, NODE, 2))
    assert wire.request(Packet(0xFF, Ping())) == Packet(NODE, Pong(1, NODE, 2))
    wire.send(encode_packet(Packet(NODE + 1, Ping())))
    wire.send(encode_packet(Packet(NODE + 1, SetAngles(1, (5000, 5000)))))
    wire.nothing_before_pong()


def test_boot_state_is_unconfigured_watchdog_and_set_angles_is_not_configured(wire) -> None:
    s = wire.state()
    assert s.flags == StatusFlag.WATCHDOG and s.seq == 0 and s.angles == (0, 0)
    assert nak(wire, Packet(NODE, SetAngles(1, (10000, 10000)))) == Nak(
        int(MsgType.SET_ANGLES), 1, ErrorCode.NOT_CONFIGURED, 0)
    wire.request(Packet(NODE, CAL[0].to_config(0, 2)))
    assert nak(wire, Packet(NODE, SetAngles(3, (10000, 10000)))).channel == 1


def test_config_refusals_keep_the_old_calibration(wire) -> None:
    configure(wire)
    good = CAL[0].to_config(0, 1)
    for bad in ({"pulse_max_us": 400}, {"angle_max": good.angle_min}, {"rate_limit": 0},
                {"adc_max": good.adc_min}):
        msg = Config(**{**good.__dict__, **bad, "seq": 7})
        assert nak(wire, Packet(NODE, msg)) == Nak(int(MsgType.CONFIG), 7, ErrorCode.OUT_OF_RANGE, 0)
    assert nak(wire, Packet(NODE, CAL[0].to_config(2, 8))) == Nak(int(MsgType.CONFIG), 8, ErrorCode.OUT_OF_RANGE, 2)
    # the old calibration stays: still configured, and a target valid under it is accepted
    assert wire.state().flags & StatusFlag.CONFIGURED
    assert wire.request(Packet(NODE, SetAngles(9, (10000, 10000)))) == Packet(NODE, Ack(int(MsgType.SET_ANGLES), 9))


def test_config_is_refused_when_it_excludes_the_held_position(wire) -> None:
    configure(wire)
    wire.request(Packet(NODE, SetAngles(1, (10000, 10000))))
    wire.state(lambda s: not s.flags & StatusFlag.MOVING and s.seq == 1, 10)
    narrow = Config(**{**CAL[0].to_config(0, 5).__dict__, "angle_min": 15000})
    assert nak(wire, Packet(NODE, narrow)) == Nak(int(MsgType.CONFIG), 5, ErrorCode.OUT_OF_RANGE, 0)


def test_out_of_range_and_wrong_count_apply_nothing(wire) -> None:
    configure(wire)
    assert nak(wire, Packet(NODE, SetAngles(2, (10000, 31000)))) == Nak(
        int(MsgType.SET_ANGLES), 2, ErrorCode.OUT_OF_RANGE, 1)
    assert nak(wire, Packet(NODE, SetAngles(3, (1000, 10000)))).channel == 0
    assert nak(wire, Packet(NODE, SetAngles(4, (10000,)))).code is ErrorCode.BAD_LENGTH
    s = wire.state()
    assert s.seq == 0 and not s.flags & StatusFlag.TARGET_VALID


def test_corrupt_oversize_and_untrusted_frames_are_nakked_bad_crc(wire) -> None:
    bad_crc = Nak(0, 0, ErrorCode.BAD_CRC, NO_CHANNEL)
    frame = bytearray(encode_packet(Packet(NODE, Ping())))
    frame[2] ^= 0x10  # a flipped bit: CRC mismatch
    for junk in (bytes(frame), b"\x05\x01\x02\x03\x00", b"\x02\x01\x00",  # COBS code past the end, too short
                 bytes(range(1, 101)) + b"\x00"):  # oversize: 100 bytes without a delimiter
        wire.send(junk)
        assert wire.reply() == Packet(NODE, bad_crc), junk
    wire.nothing_before_pong()  # back in sync after each


def test_trusted_errors_carry_type_and_seq(wire) -> None:
    configure(wire)
    wire.send(encode_frame(bytes((1, 0x77, NODE, 9, 0))))
    assert wire.reply() == Packet(NODE, Nak(0x77, 9, ErrorCode.UNKNOWN_TYPE, NO_CHANNEL))
    wire.send(encode_frame(bytes((2, 0x01, NODE))))
    assert wire.reply() == Packet(NODE, Nak(0x01, 0, ErrorCode.BAD_VERSION, NO_CHANNEL))
    wire.send(encode_frame(bytes((1, 0x20, NODE, 5, 0, 1))))  # CONFIG of 3 bytes
    assert wire.reply() == Packet(NODE, Nak(0x20, 5, ErrorCode.BAD_LENGTH, NO_CHANNEL))
    wire.send(encode_frame(bytes((1, 0x31, NODE, 6, 0, 2))))  # ESTOP engage=2
    assert wire.reply() == Packet(NODE, Nak(0x31, 6, ErrorCode.OUT_OF_RANGE, NO_CHANNEL))
    wire.send(encode_frame(bytes((1, 0x11, NODE, 1, 0, 0))))  # a STATE of 3 bytes: bad length
    assert wire.reply() == Packet(NODE, Nak(0x11, 1, ErrorCode.BAD_LENGTH, NO_CHANNEL))
    # well-formed node -> host types, and errors of frames for another node, are ignored
    wire.send(encode_packet(Packet(NODE, State(1, StatusFlag.NONE, (0, 0)))))
    wire.send(encode_packet(Packet(NODE, Ack(1, 2))))
    wire.send(encode_frame(bytes((1, 0x77, NODE + 1, 9, 0))))
    wire.nothing_before_pong()


def test_estop_latches_holds_where_it_is_and_refuses_targets_until_released(wire) -> None:
    configure(wire)
    assert wire.request(Packet(NODE, SetAngles(1, (10000, 10000)))).message == Ack(int(MsgType.SET_ANGLES), 1)
    moving = wire.state(lambda s: s.flags & StatusFlag.MOVING)  # on its way to 1.0 rad at 1 rad/s
    assert wire.request(Packet(NODE, Estop(2, True))) == Packet(NODE, Ack(int(MsgType.ESTOP), 2))
    held = wire.state(lambda s: s.flags & StatusFlag.ESTOP and not s.flags & StatusFlag.MOVING)
    assert abs(held.angles[0] - 10000) > 1000, (moving, held)  # stopped short of the target
    assert nak(wire, Packet(NODE, SetAngles(3, (12000, 12000)))).code is ErrorCode.ESTOPPED
    since = time.monotonic()
    later = wire.state(lambda s: time.monotonic() - since > 0.3)
    assert abs(later.angles[0] - held.angles[0]) < 100 and later.seq == 1
    assert wire.request(Packet(NODE, Estop(4, False))) == Packet(NODE, Ack(int(MsgType.ESTOP), 4))
    assert not wire.state(lambda s: not s.flags & StatusFlag.ESTOP).flags & StatusFlag.ESTOP
    assert wire.request(Packet(NODE, SetAngles(5, (12000, 12000)))).message == Ack(int(MsgType.SET_ANGLES), 5)


@pytest.mark.parametrize("node", TIMED, indirect=True)
def test_slew_at_the_rate_limit_and_watchdog_hold(wire) -> None:
    configure(wire)
    wire.request(Packet(NODE, SetAngles(1, (10000, 10000))))
    for _ in range(200):  # heartbeats until it got there (1 rad/s)
        wire.send(encode_packet(Packet(NODE, Heartbeat())))
        s = wire.state(timeout=REPLY_S)
        if not s.flags & StatusFlag.MOVING and all(abs(a - 10000) < 175 for a in s.angles):
            break
    else:
        raise AssertionError("did not reach 1.0 rad")
    # 1.0 -> 2.0 rad at 1 rad/s: about 1 s of travel; heartbeats keep the watchdog quiet. Timed
    # from before the send (the slew cannot start earlier): from the ACK's arrival, a reply
    # delayed on a loaded machine made the travel look short (0.946 s seen)
    t0 = time.monotonic()
    assert wire.request(Packet(NODE, SetAngles(2, (20000, 20000)))).message == Ack(int(MsgType.SET_ANGLES), 2)
    midway = None
    while True:
        wire.send(encode_packet(Packet(NODE, Heartbeat())))
        s = wire.state(timeout=REPLY_S)
        if midway is None and s.angles[0] >= 15000:
            midway = time.monotonic() - t0
        if not s.flags & StatusFlag.MOVING:
            break
        assert time.monotonic() - t0 < 5, "still moving after 5 s"
    travel = time.monotonic() - t0
    # 1 rad at 1 rad/s; upper bounds leave room for a loaded machine delaying the STATEs
    assert midway is not None and 0.4 <= midway <= 1.2, midway
    assert 0.95 <= travel <= 2.5, travel
    assert s.flags & StatusFlag.WATCHDOG == 0
    # silence: the node holds where it is and flags WATCHDOG. Timed from before the send (the
    # node's last contact is later): from the ACK's arrival, a delayed reply made the silence
    # look short (0.443 s seen on a loaded machine)
    silent = time.monotonic()
    wire.request(Packet(NODE, SetAngles(3, (12000, 12000))))
    s = wire.state(lambda s: s.flags & StatusFlag.WATCHDOG, 3)
    assert 0.45 <= time.monotonic() - silent  # not before half a second of silence
    held = s.angles[0]
    tripped = time.monotonic()
    later = wire.state(lambda s: time.monotonic() - tripped > 0.3, 2)  # the hold lasts
    assert held > 12000 + 500 and abs(later.angles[0] - held) < 100  # stopped well short of 1.2 rad
    assert not later.flags & StatusFlag.MOVING
    wire.send(encode_packet(Packet(NODE, Heartbeat())))
    assert not wire.state(lambda s: not s.flags & StatusFlag.WATCHDOG).flags & StatusFlag.WATCHDOG


def errors_deg(states: list[State], expected_rad: tuple[float, ...]) -> list[list[float]]:
    return [[math.degrees(a - t) for a, t in zip(s.angles_rad, expected_rad, strict=True)] for s in states]


def settled(wire: Wire, command: SetAngles, expected_rad: tuple[float, ...], timeout: float = 10.0) -> list[State]:
    """Send ``command`` until its STATE is no longer MOVING, then ``SETTLED_STATES`` STATEs in a row
    every angle of which is within ``ACCURACY_DEG`` of ``expected_rad``, among the next
    ``ARRIVAL_STATES`` (MOVING is the command's: the servo arrives after its own lag, longer after
    a stall of the node on a loaded machine). Counted in STATEs, 20 ms each of the node's time.
    The command is re-sent (same seq: re-applied, harmless) with every STATE read, as a host streams
    its setpoint: a stalled test on a loaded machine would otherwise let the node's watchdog hold
    it short of the target (seen once: channel 1 held at 76 deg on its way to 60)."""
    seq = command.seq
    frame = encode_packet(Packet(NODE, command))
    deadline = time.monotonic() + timeout
    while True:
        wire.send(frame)
        s = wire.state(timeout=REPLY_S)
        if s.seq == seq and not s.flags & StatusFlag.MOVING:
            break
        assert time.monotonic() < deadline, f"seq {seq} still moving after {timeout} s: {s}"
    run: list[State] = []
    seen: list[State] = []
    while len(run) < SETTLED_STATES:
        assert len(seen) < ARRIVAL_STATES, (
            f"no {SETTLED_STATES} STATEs in a row within {ACCURACY_DEG} deg of {expected_rad}: "
            f"errors (deg) {errors_deg(seen[-SETTLED_STATES:], expected_rad)}")
        wire.send(frame)
        s = wire.state(lambda s: s.seq == seq, REPLY_S)
        seen.append(s)
        ok = s.flags == StatusFlag.CONFIGURED | StatusFlag.TARGET_VALID and all(
            abs(e) <= ACCURACY_DEG for e in errors_deg([s], expected_rad)[0])
        run = [*run, s] if ok else []
    wire.send(encode_packet(Packet(NODE, Ping())))  # the ACKs of the re-sent command all come before its PONG
    while wire.reply() != Packet(NODE, Pong(1, NODE, 2)):
        pass
    return run


@pytest.mark.parametrize("node", TIMED, indirect=True)
def test_settled_angles_are_within_the_accuracy_of_a_calibrated_node(wire) -> None:
    """The same tolerance for model and firmware, on STATEs in a row once the servo arrived."""
    configure(wire)
    for seq, target_deg in ((77, (100.0, 60.0)), (78, (25.0, 165.0)), (79, (135.0, 90.0))):
        target = tuple(math.radians(a) for a in target_deg)
        command = SetAngles.from_rad(seq, target)
        assert wire.request(Packet(NODE, command)).message == Ack(int(MsgType.SET_ANGLES), seq)
        settled(wire, command, target)


# (the pot as built, the adc band the host sends): a band that is not the pot's reads wrong
# angles, alike on both nodes; the right band reaches the target whatever the pot's band is.
BANDS = {
    "full-scale-band": (BoardPhysics(), (0, 4095)),
    "pot-300-3700-sent-200-3900": (BoardPhysics(pot_lo=300, pot_hi=3700), (200, 3900)),
    "pot-300-3700-calibrated": (BoardPhysics(pot_lo=300, pot_hi=3700), (300, 3700)),
}


@pytest.mark.parametrize("kind", ["model", "micropython-direct"])
@pytest.mark.parametrize("band", list(BANDS))
def test_measured_angles_come_from_the_pot_not_from_the_calibration(kind, band) -> None:
    physics, adc = BANDS[band]
    cals = [replace(c, adc_min=adc[0], adc_max=adc[1]) for c in CAL]
    if kind == "model":
        emu = SocketEmulator(FirmwareNode(NODE, 2, seed=1, physics=physics)).start()
    else:
        emu = MicroPythonEmulator(FirmwareNode(NODE, 2), direct=True, sim=physics.sim_settings(),
                                  start_timeout_s=START_S).start()
    wire = Wire(emu.path)
    try:
        for ch in range(2):
            assert wire.request(Packet(NODE, cals[ch].to_config(ch, ch))).message == Ack(int(MsgType.CONFIG), ch)
        target = (math.radians(100), math.radians(60))
        # the document's theta(adc) of what this pot reads at the pulse of the target
        expected = tuple(c.angle_from_adc(math.floor(physics.pot_counts(c.pulse_from_angle(t))))
                         for c, t in zip(cals, target, strict=True))
        settled(wire, SetAngles.from_rad(77, target), expected)
    finally:
        wire.close()
        emu.stop()
    miss = max(abs(math.degrees(e - t)) for e, t in zip(expected, target, strict=True))
    assert (miss < 0.1) == band.endswith("calibrated"), miss  # 3.4 deg off with the full-scale band
