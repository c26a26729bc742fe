"""Host entry of the firmware under the MicroPython unix port: the board's ``app.main`` with an
observer that reports on stderr what the harness checks (
one line per event, see ``StderrObserver``)."""

import gc
import sys

import app


class StderrObserver:
    """Lines: ``A ms seq t...`` applied targets, ``C ms`` contact, ``N code`` NAK sent,
    ``W ms last_contact_ms`` watchdog trip, ``S ms flags cmd... | tgt...`` at each STATE
    (commanded/targets in 1e-6 rad, ``-`` without a target), ``H free alloc`` heap every 50th STATE."""

    def __init__(self):
        self.out = sys.stderr
        self.states = 0

    def applied(self, now, seq, frame, off, count):
        vals = []
        for k in range(count):
            v = frame[off + 2 * k] | (frame[off + 2 * k + 1] << 8)
            vals.append(str(v - 0x10000 if v & 0x8000 else v))
        self.out.write("A %d %d %s\n" % (now, seq, " ".join(vals)))

    def contact(self, now):
        self.out.write("C %d\n" % now)

    def nak(self, code):
        self.out.write("N %d\n" % code)

    def tripped(self, now, last_contact):
        self.out.write("W %d %d\n" % (now, last_contact))

    def state(self, now, flags, channels):
        cmd = " ".join(str(c.commanded) if c.has_target else "-" for c in channels)
        tgt = " ".join(str(c.target) if c.has_target else "-" for c in channels)
        self.out.write("S %d %d %s | %s\n" % (now, flags, cmd, tgt))
        self.states += 1
        if self.states % 50 == 1:
            self.out.write("H %d %d\n" % (gc.mem_free(), gc.mem_alloc()))


sys.stderr.write("R\n")  # started (the line, fd 0, is open: bytes sent meanwhile wait there)
app.main(None if "--quiet" in sys.argv else StderrObserver())
