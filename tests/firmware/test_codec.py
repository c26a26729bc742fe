"""Property tests of the elbow-controller codec (framing, CRC, messages)."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_iface.codec import (
    FrameError,
    FrameErrorKind,
    StreamDecoder,
    crc16,
    decode_frame,
    encode_frame,
    encode_packet,
    encode_payload,
)
from firmware_iface.errors import MessageError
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
from firmware_iface.protocol import MAX_CHANNELS, MAX_WIRE_FRAME, ErrorCode, StatusFlag

pytestmark = pytest.mark.timeout(60)

# Deterministic examples: the suite is reproducible in CI and bounded in time.
PROPS = settings(max_examples=150, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow])

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-0x8000, 0x7FFF)
angles = st.lists(i16, min_size=1, max_size=MAX_CHANNELS).map(tuple)

messages = st.one_of(
    st.just(Ping()),
    st.builds(Pong, u8, u8, u8),
    st.builds(SetAngles, u16, angles),
    st.builds(State, u16, u16.map(StatusFlag), angles),
    st.builds(Config, u16, u8, u16, u16, i16, i16, i16, u16, u16, u16),
    st.just(Heartbeat()),
    st.builds(Estop, u16, st.booleans()),
    st.builds(Ack, u8, u16),
    st.builds(Nak, u8, u16, st.sampled_from(list(ErrorCode)), u8),
)
packets = st.builds(Packet, u8, messages)


def decode_all(data: bytes) -> list:
    return StreamDecoder().feed(data)


def test_crc_is_ccitt_false() -> None:
    assert crc16(b"123456789") == 0x29B1


@PROPS
@given(packets)
def test_every_packet_round_trips(packet: Packet) -> None:
    wire = encode_packet(packet)
    assert wire.endswith(b"\x00") and wire.count(0) == 1
    assert len(wire) <= MAX_WIRE_FRAME
    assert decode_all(wire) == [packet]


@PROPS
@given(packets, st.data())
def test_single_bit_flip_on_the_wire_never_yields_other_content(packet: Packet, data) -> None:
    wire = bytearray(encode_packet(packet))
    pos = data.draw(st.integers(0, len(wire) - 1))
    wire[pos] ^= 1 << data.draw(st.integers(0, 7))
    out = decode_all(bytes(wire) + b"\x00")
    assert all(item == packet for item in out if isinstance(item, Packet))
    assert not any(isinstance(item, Packet) for item in out) or pos == len(wire) - 1


@PROPS
@given(packets, st.data())
def test_single_byte_change_on_the_wire_never_yields_other_content(packet: Packet, data) -> None:
    wire = bytearray(encode_packet(packet))
    pos = data.draw(st.integers(0, len(wire) - 2))  # any byte but the delimiter
    wire[pos] ^= data.draw(st.integers(1, 0xFF))
    out = decode_all(bytes(wire) + b"\x00")
    assert [item for item in out if isinstance(item, Packet)] == []
    assert out, "a corrupted frame must be reported as an error"


@PROPS
@given(packets, st.data())
def test_any_error_within_one_byte_of_the_frame_is_detected(packet: Packet, data) -> None:
    """CRC-16 detects every burst of <= 16 bits in the decoded frame (payload + CRC)."""
    payload = encode_payload(packet)
    wire = bytearray(encode_frame(payload))
    from cobs import cobs

    raw = bytearray(cobs.decode(bytes(wire[:-1])))
    pos = data.draw(st.integers(0, len(raw) - 1))
    raw[pos] ^= data.draw(st.integers(1, 0xFF))
    out = decode_frame(cobs.encode(bytes(raw)))
    assert isinstance(out, FrameError) and out.kind is FrameErrorKind.CRC


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=600))
def test_arbitrary_bytes_never_raise(blob: bytes) -> None:
    dec = StreamDecoder()
    out = dec.feed(blob)
    assert all(isinstance(item, (Packet, FrameError)) for item in out)
    assert dec.stats.frames + dec.stats.error_count == len(out)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.lists(st.binary(max_size=80), max_size=20))
def test_arbitrary_chunks_never_raise_and_chunking_does_not_matter(chunks: list[bytes]) -> None:
    dec = StreamDecoder()
    out = [item for chunk in chunks for item in dec.feed(chunk)]
    assert out == decode_all(b"".join(chunks))


@PROPS
@given(st.lists(packets, min_size=1, max_size=8), st.data())
def test_frames_split_at_arbitrary_boundaries_decode_the_same(batch: list[Packet], data) -> None:
    stream = b"".join(encode_packet(p) for p in batch)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=12)))
    dec = StreamDecoder()
    out = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        out.extend(dec.feed(stream[a:b]))
    assert out == batch


@PROPS
@given(st.binary(max_size=200), packets)
def test_decoder_resynchronises_after_noise(noise: bytes, packet: Packet) -> None:
    out = decode_all(noise + b"\x00" + encode_packet(packet))
    assert out[-1] == packet
    assert all(isinstance(item, FrameError) for item in out[:-1])


def test_oversize_frame_is_rejected_once_and_the_next_frame_decodes() -> None:
    good = Packet(3, SetAngles(1, (1000, 2000)))
    dec = StreamDecoder()
    out = dec.feed(b"\x01" * (MAX_WIRE_FRAME * 3))
    out += dec.feed(b"\x02" * 10 + b"\x00" + encode_packet(good))
    assert out == [FrameError(FrameErrorKind.OVERSIZE), good]
    assert dec.stats.errors[FrameErrorKind.OVERSIZE] == 1


def test_wrong_version_type_and_length_are_typed_errors_with_trusted_header() -> None:
    def frame(payload: bytes) -> bytes:
        return encode_frame(payload)

    out = decode_all(
        frame(bytes((2, 0x10, 4, 1, 0, 0, 0)))  # version 2
        + frame(bytes((1, 0x77, 4, 9, 0)))  # unknown type
        + frame(bytes((1, 0x10, 4, 5, 0, 1)))  # SET_ANGLES with half an angle
        + frame(bytes((1, 0x31, 4, 5, 0, 7)))  # ESTOP engage=7
    )
    assert [(e.kind, e.msg_type, e.node, e.seq) for e in out] == [
        (FrameErrorKind.BAD_VERSION, 0x10, 4, 1),
        (FrameErrorKind.UNKNOWN_TYPE, 0x77, 4, 9),
        (FrameErrorKind.BAD_LENGTH, 0x10, 4, 5),
        (FrameErrorKind.BAD_FIELD, 0x31, 4, 5),
    ]
    assert [e.kind.nak_code for e in out] == [
        ErrorCode.BAD_VERSION, ErrorCode.UNKNOWN_TYPE, ErrorCode.BAD_LENGTH, ErrorCode.OUT_OF_RANGE]


@pytest.mark.parametrize(
    "make",
    [
        lambda: SetAngles(70000, (1,)),
        lambda: SetAngles(1, ()),
        lambda: SetAngles(1, (40000,)),
        lambda: SetAngles(1, tuple(range(MAX_CHANNELS + 1))),
        lambda: Config(1, 300, 500, 2500, 0, 1, 0, 1, 0, 1),
        lambda: Estop(1, 1),
        lambda: Nak(0, 0, 99, 0),
        lambda: Packet(256, Ping()),
    ],
)
def test_fields_outside_their_wire_type_are_refused(make) -> None:
    with pytest.raises(MessageError):
        make()


def test_set_angles_from_rad_quantizes_to_1e_4_rad() -> None:
    msg = SetAngles.from_rad(3, [0.34906, 2.96706])
    assert msg.targets == (3491, 29671)
    assert msg.targets_rad == pytest.approx((0.3491, 2.9671))
