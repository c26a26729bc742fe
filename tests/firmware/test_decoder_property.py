"""Property: the firmware's decoder (under the real MicroPython interpreter) makes the same
decision as the host codec on every frame of random byte streams: the same frames, the same
errors (kind, and type/node/seq when the CRC passed), in the same order."""

from __future__ import annotations

import subprocess

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_iface.codec import FrameError, FrameErrorKind, StreamDecoder, encode_frame, encode_packet
from firmware_iface.messages import Config, Estop, Packet, Ping, SetAngles, State
from firmware_iface.micropython_emulator import FIRMWARE_DIR, HOST_DIR, find_micropython
from firmware_iface.protocol import StatusFlag

pytestmark = pytest.mark.timeout(120)
KINDS = {FrameErrorKind.OVERSIZE: 1, FrameErrorKind.COBS: 2, FrameErrorKind.TOO_SHORT: 3, FrameErrorKind.CRC: 4,
         FrameErrorKind.BAD_VERSION: 5, FrameErrorKind.UNKNOWN_TYPE: 6, FrameErrorKind.BAD_LENGTH: 7,
         FrameErrorKind.BAD_FIELD: 8}


@pytest.fixture(scope="module")
def probe():
    proc = subprocess.Popen([find_micropython(), str(HOST_DIR / "decode_probe.py")], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True,
                            env={"MICROPYPATH": f"{FIRMWARE_DIR}"})
    yield proc
    proc.stdin.close()
    proc.wait(timeout=5)


def host_decisions(chunks: list[bytes]) -> list[str]:
    dec = StreamDecoder()
    out = []
    for chunk in chunks:
        for item in dec.feed(chunk):
            if isinstance(item, FrameError):
                def v(x):
                    return "-" if x is None else str(x)
                out.append(f"E {KINDS[item.kind]} {v(item.msg_type)} {v(item.node)} {v(item.seq)}")
            else:
                out.append(f"F {int(item.message.TYPE)} {item.node} {item.message.encode_body().hex()}")
    return out


def firmware_decisions(probe, chunks: list[bytes]) -> list[str]:
    probe.stdin.write(",".join(c.hex() for c in chunks) + "\n")
    probe.stdin.flush()
    line = probe.stdout.readline()
    assert line, "probe died"
    return [d for d in line.rstrip("\n").split(";") if d]


VALID = [encode_packet(p) for p in (
    Packet(4, Ping()), Packet(4, SetAngles(7, (10000, -2000))), Packet(255, Estop(3, True)),
    Packet(4, Config(1, 0, 500, 2500, 3491, 29671, 0, 1000, 200, 3900)),
    Packet(4, State(9, StatusFlag.CONFIGURED, (1, 2, 3))))]
TYPES = (0x01, 0x02, 0x10, 0x11, 0x20, 0x30, 0x31, 0x40, 0x41, 0x77)
# frames with a good CRC: a known type (or not), node 4 or another, a body of any size near the right one
checked = st.builds(lambda v, t, n, body: encode_frame(bytes((v, t, n)) + body),
                    st.sampled_from((1, 1, 1, 2)), st.sampled_from(TYPES), st.sampled_from((4, 5, 255)),
                    st.binary(max_size=22))
frames = st.sampled_from(VALID) | checked | st.binary(max_size=70).map(encode_frame)
noise = st.binary(max_size=90)


@st.composite
def streams(draw) -> list[bytes]:
    parts = draw(st.lists(st.one_of(frames, noise, frames.map(lambda f: bytes(f[:-1]))), max_size=8))
    data = bytearray(b"".join(parts))
    for _ in range(draw(st.integers(0, 3))):  # flip some bytes anywhere
        if data:
            k = draw(st.integers(0, len(data) - 1))
            data[k] ^= draw(st.integers(1, 255))
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=4)))
    return [bytes(data[a:b]) for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]


@settings(max_examples=400, deadline=None)
@given(streams())
@example([b"\x00".join(VALID)])
@example([bytes(range(1, 120)) + b"\x00" + VALID[0]])
@example([b"\x02\x01\x00", b"\x05\x01\x02", b"\x03\x00"])
@example([encode_frame(bytes((1, 0x41, 4, 0x10, 1, 0, code, 0xFF))) for code in range(9)])
def test_firmware_decoder_decides_as_the_host_codec(probe, chunks) -> None:
    assert firmware_decisions(probe, chunks) == host_decisions(chunks)
