"""The firmware state machine (pure, time passed in): commands, NAK codes, slew, watchdog, ESTOP."""

from __future__ import annotations

import math

import pytest

from firmware_iface.board_physics import BoardPhysics
from firmware_iface.calibration import ChannelCalibration
from firmware_iface.codec import FrameError, FrameErrorKind, StreamDecoder, encode_frame
from firmware_iface.firmware_model import FirmwareNode
from firmware_iface.messages import (
    Ack,
    Estop,
    Heartbeat,
    Nak,
    Packet,
    Ping,
    Pong,
    SetAngles,
    State,
)
from firmware_iface.protocol import BROADCAST_NODE, NO_CHANNEL, ErrorCode, MsgType, StatusFlag

pytestmark = pytest.mark.timeout(30)

CAL = ChannelCalibration(500, 2500, math.radians(20), math.radians(170), rate_limit_rad_s=1.0,
                         adc_min=200, adc_max=3900).quantized()


def configured(node_id: int = 5, noise: float = 0.0) -> FirmwareNode:
    node = FirmwareNode(node_id, 2, physics=BoardPhysics(noise_counts=noise))
    for ch in range(2):
        assert node.handle(Packet(node_id, CAL.to_config(ch, 100 + ch)), 0.0) == [
            Packet(node_id, Ack(int(MsgType.CONFIG), 100 + ch))]
    return node


def nak(node: FirmwareNode, packet: Packet, now: float = 0.0) -> Nak:
    (reply,) = node.handle(packet, now)
    assert isinstance(reply.message, Nak), reply
    return reply.message


def test_ping_answers_pong_and_other_nodes_are_ignored() -> None:
    node = FirmwareNode(5, 2)
    assert node.handle(Packet(5, Ping()), 0) == [Packet(5, Pong(1, 5, 2))]
    assert node.handle(Packet(BROADCAST_NODE, Ping()), 0) == [Packet(5, Pong(1, 5, 2))]
    assert node.handle(Packet(6, Ping()), 0) == []
    assert node.handle(Packet(6, SetAngles(1, (5000, 5000))), 0) == []


def test_set_angles_before_config_is_not_configured() -> None:
    node = FirmwareNode(5, 2)
    assert nak(node, Packet(5, SetAngles(1, (10000, 10000)))) == Nak(
        int(MsgType.SET_ANGLES), 1, ErrorCode.NOT_CONFIGURED, 0)
    assert node.applied == type(node.applied)()


def test_out_of_range_names_the_channel_and_applies_nothing() -> None:
    node = configured()
    assert nak(node, Packet(5, SetAngles(2, (10000, 31000)))) == Nak(
        int(MsgType.SET_ANGLES), 2, ErrorCode.OUT_OF_RANGE, 1)
    assert node.targets_rad() == (None, None) and not node.applied


def test_wrong_channel_count_is_bad_length() -> None:
    node = configured()
    assert nak(node, Packet(5, SetAngles(3, (10000,)))).code is ErrorCode.BAD_LENGTH


def test_corrupt_frames_are_nakked_bad_crc_and_trusted_errors_carry_type_and_seq() -> None:
    node = configured()
    (bad,) = StreamDecoder().feed(b"\x05\x01\x02\x03\x00")
    assert nak(node, bad) == Nak(0, 0, ErrorCode.BAD_CRC, NO_CHANNEL)
    (unknown,) = StreamDecoder().feed(encode_frame(bytes((1, 0x77, 5, 9, 0))))
    assert nak(node, unknown) == Nak(0x77, 9, ErrorCode.UNKNOWN_TYPE, NO_CHANNEL)
    assert node.handle(FrameError(FrameErrorKind.BAD_LENGTH, 0x10, 6, 1), 0) == []  # not for us


def test_bad_config_values_are_refused() -> None:
    node = FirmwareNode(5, 2)
    bad = CAL.to_config(0, 1).__class__(**{**CAL.to_config(0, 1).__dict__, "pulse_max_us": 400})
    assert nak(node, Packet(5, bad)) == Nak(int(MsgType.CONFIG), 1, ErrorCode.OUT_OF_RANGE, 0)
    assert nak(node, Packet(5, CAL.to_config(2, 2))).channel == 2


def test_targets_are_reached_at_the_rate_limit() -> None:
    node = configured()
    node.handle(Packet(5, Heartbeat()), 0.0)
    node.tick(0.0)
    start = node.positions_rad()
    assert node.handle(Packet(5, SetAngles(7, (10000, 20000))), 0.0) == [
        Packet(5, Ack(int(MsgType.SET_ANGLES), 7))]
    t = 0.0
    for _ in range(25):  # 0.25 s at 1 rad/s: 0.25 rad of travel at most
        t += 0.01
        node.handle(Packet(5, Heartbeat()), t)
        node.tick(t)
    moved = [abs(p - s) for p, s in zip(node.positions_rad(), start, strict=True)]
    assert moved == pytest.approx([0.25, 0.25], abs=1e-9)
    assert node.flags & StatusFlag.MOVING
    for _ in range(100):
        t += 0.01
        node.handle(Packet(5, Heartbeat()), t)
        node.tick(t)
    assert node.positions_rad() == pytest.approx((1.0, 2.0))
    state = node.state().message
    assert isinstance(state, State) and state.seq == 7
    assert state.flags == StatusFlag.CONFIGURED | StatusFlag.TARGET_VALID
    assert all(abs(a - b) < math.radians(0.1) for a, b in zip(state.angles_rad, (1.0, 2.0), strict=True))


def test_watchdog_holds_position_and_flags_after_half_a_second_of_silence() -> None:
    node = configured()
    node.handle(Packet(5, SetAngles(1, (10000, 10000))), 0.0)
    node.tick(0.0)
    node.tick(0.49)
    assert not node.flags & StatusFlag.WATCHDOG and node.watchdog_trips == 0
    node.tick(0.51)
    assert node.flags & StatusFlag.WATCHDOG and node.watchdog_trips == 1
    held = node.positions_rad()
    assert node.targets_rad() == held  # holds where it was, does not go on to the target
    node.tick(1.5)
    assert node.positions_rad() == held
    node.handle(Packet(5, Heartbeat()), 1.6)
    assert not node.flags & StatusFlag.WATCHDOG


def test_estop_holds_and_refuses_targets_until_released() -> None:
    node = configured()
    node.handle(Packet(5, SetAngles(1, (10000, 10000))), 0.0)
    node.tick(0.0)
    node.tick(0.1)
    assert node.handle(Packet(5, Estop(2, True)), 0.1) == [Packet(5, Ack(int(MsgType.ESTOP), 2))]
    held = node.positions_rad()
    assert node.flags & StatusFlag.ESTOP and node.targets_rad() == held
    assert nak(node, Packet(5, SetAngles(3, (12000, 12000))), 0.2).code is ErrorCode.ESTOPPED
    node.handle(Packet(5, Heartbeat()), 0.3)
    node.tick(0.3)
    assert node.positions_rad() == held
    node.handle(Packet(5, Estop(4, False)), 0.3)
    assert node.handle(Packet(5, SetAngles(5, (12000, 12000))), 0.3)[0].message == Ack(
        int(MsgType.SET_ANGLES), 5)
