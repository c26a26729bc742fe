"""Host entry of the firmware under the MicroPython unix port: the board's ``app.main`` with an
observer that reports on stderr what the harness checks (one line per event, see
``StderrObserver``); ``--quiet``: the heap lines only."""

import gc
import sys

import app


class HeapObserver:
    """Only ``H free live_free`` once a second (every 50th STATE): ``gc.mem_free()`` as the loop
    left it (garbage included: the high-water mark) and after a ``gc.collect()`` (live data
    only: a leak shows as a downward trend)."""

    def __init__(self):
        self.out = sys.stderr
        self.states = 0

    def applied(self, now, seq, frame, off, count):
        pass

    def contact(self, now):
        pass

    def nak(self, code):
        pass

    def tripped(self, now, last_contact):
        pass

    def state(self, now, flags, channels):
        self.states += 1
        if self.states % 50 == 1:
            free = gc.mem_free()
            gc.collect()
            self.out.write("H %d %d\n" % (free, gc.mem_free()))


class StderrObserver(HeapObserver):
    """Lines: ``A ms seq t...`` applied targets, ``C ms`` contact, ``N code`` NAK sent,
    ``W ms last_contact_ms`` watchdog trip, ``S ms flags cmd... | tgt...`` at each STATE
    (commanded/targets in 1e-6 rad, ``-`` without a target), and the heap lines of ``HeapObserver``."""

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
        HeapObserver.state(self, now, flags, channels)
        cmd = " ".join(str(c.commanded) if c.has_target else "-" for c in channels)
        tgt = " ".join(str(c.target) if c.has_target else "-" for c in channels)
        self.out.write("S %d %d %s | %s\n" % (now, flags, cmd, tgt))


sys.stderr.write("R\n")  # started (the line, fd 0, is open: bytes sent meanwhile wait there)
app.main(HeapObserver() if "--quiet" in sys.argv else StderrObserver())
