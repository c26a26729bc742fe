"""COBS framing and CRC-16/CCITT-FALSE with preallocated buffers (no allocation per byte/frame).

``Decoder.feed`` collects bytes up to each 0x00, drops runs longer than ``MAX_WIRE - 1`` as one
oversize error, COBS-decodes, checks length and CRC, and hands the frame (CRC stripped) or
the error to a sink: ``sink.on_frame(buf, n)`` / ``sink.on_error(kind, buf, n)``.
``Encoder.frame`` turns a payload into wire bytes (COBS + delimiter) in its own buffer and
returns a preallocated memoryview of exactly those bytes (slicing would allocate one).
"""

from array import array

from micropython import const
from wire import E_COBS, E_CRC, E_OVERSIZE, E_TOO_SHORT, MAX_WIRE

_LIMIT = const(65)  # MAX_WIRE - 1: bytes a frame may have before its delimiter
_MIN_FRAME = const(5)  # header + CRC


def _crc_table():
    table = array("H", bytes(512))
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        table[i] = crc
    return table


class Crc16:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF), table-driven."""

    def __init__(self):
        self.table = _crc_table()

    def compute(self, buf, n):
        """CRC of ``buf[:n]``."""
        table = self.table
        crc = 0xFFFF
        for k in range(n):
            crc = ((crc << 8) & 0xFF00) ^ table[(crc >> 8) ^ buf[k]]
        return crc


def cobs_decode(src, n, dst):
    """COBS-decode ``src[:n]`` (no zero bytes) into ``dst``; decoded length, or -1 if invalid."""
    i = 0
    o = 0
    while True:
        code = src[i]
        i += 1
        end = i + code - 1
        if end > n:
            return -1
        while i < end:
            dst[o] = src[i]
            o += 1
            i += 1
        if i < n:
            if code < 0xFF:
                dst[o] = 0
                o += 1
        else:
            return o


class Decoder:
    """Incremental, resynchronising frame decoder (one per line)."""

    def __init__(self, crc):
        self.crc = crc
        self.raw = bytearray(MAX_WIRE)
        self.frame = bytearray(MAX_WIRE)
        self.count = 0
        self.skipping = False
        self.frames = 0
        self.errors = 0

    def reset(self):
        self.count = 0
        self.skipping = False

    def feed(self, data, n, sink):
        """Process ``data[:n]``; calls ``sink`` for every complete frame or error."""
        raw = self.raw
        for k in range(n):
            b = data[k]
            if b == 0:
                if self.skipping:
                    self.skipping = False
                elif self.count:
                    self._finish(sink)
                self.count = 0
            elif not self.skipping:
                if self.count == _LIMIT:
                    self.count = 0
                    self.skipping = True
                    self._error(E_OVERSIZE, sink, 0)
                else:
                    raw[self.count] = b
                    self.count += 1

    def _finish(self, sink):
        frame = self.frame
        n = cobs_decode(self.raw, self.count, frame)
        if n < 0:
            self._error(E_COBS, sink, 0)
        elif n < _MIN_FRAME:
            self._error(E_TOO_SHORT, sink, 0)
        elif self.crc.compute(frame, n - 2) != frame[n - 2] | (frame[n - 1] << 8):
            self._error(E_CRC, sink, 0)
        else:
            self.frames += 1
            sink.on_frame(frame, n - 2)

    def _error(self, kind, sink, n):
        self.errors += 1
        sink.on_error(kind, self.frame, n)


class Encoder:
    """Builds outgoing frames: ``payload`` is filled by the caller, ``frame(n)`` encodes it."""

    def __init__(self, crc):
        self.crc = crc
        self.payload = bytearray(MAX_WIRE)
        self.wire = bytearray(MAX_WIRE + 2)
        view = memoryview(self.wire)
        self.views = [view[:k] for k in range(MAX_WIRE + 3)]

    def frame(self, n):
        """Append the CRC to ``payload[:n]`` and COBS-encode it: the wire bytes (delimiter included)."""
        p = self.payload
        crc = self.crc.compute(p, n)
        p[n] = crc & 0xFF
        p[n + 1] = crc >> 8
        n += 2
        w = self.wire
        code_at = 0
        o = 1
        code = 1
        for k in range(n):
            b = p[k]
            if b == 0:
                w[code_at] = code
                code_at = o
                o += 1
                code = 1
            else:
                w[o] = b
                o += 1
                code += 1
                if code == 0xFF:
                    w[code_at] = code
                    code_at = o
                    o += 1
                    code = 1
        w[code_at] = code
        w[o] = 0
        return self.views[o + 1]
