"""Host probe: the firmware's decoder and message checks on byte streams from stdin.

Each input line is one stream as hex chunks separated by ``,``; for each, one output line of
``;``-separated decisions: ``F type node bodyhex`` for a well-formed frame, ``E kind type node
seq`` for a dropped one (``wire.E_*``; ``-`` where the host codec has no value), ``.`` ends."""

import sys

import wire
from framing import Crc16, Decoder


class Recorder:
    def __init__(self):
        self.out = []

    def on_error(self, kind, frame, n):
        if kind <= wire.E_CRC:
            self.out.append("E %d - - -" % kind)
        else:
            seq = "%d" % wire.u16(frame, 3) if n - 3 >= 2 else "-"
            self.out.append("E %d %d %d %s" % (kind, frame[1], frame[2], seq))

    def on_frame(self, frame, n):
        err = wire.check_body(frame, n)
        if err:
            self.on_error(err, frame, n)
        else:
            self.out.append("F %d %d %s" % (frame[1], frame[2], bytes(frame[3:n]).hex()))


crc = Crc16()
while True:
    line = sys.stdin.readline()
    if not line:
        break
    dec = Decoder(crc)
    rec = Recorder()
    for chunk in line.strip().split(","):
        data = bytes.fromhex(chunk)
        dec.feed(data, len(data), rec)
    sys.stdout.write(";".join(rec.out) + "\n")
    sys.stdout.flush()
