"""Host probe: allocation and time of the firmware's hot paths under the MicroPython unix port.

Builds the real ``app.Firmware`` on the ``machine`` stand-in with a line that records writes,
configures both channels and sets targets through the real decoder, then measures (``gc``
disabled while counting): bytes allocated per control tick, per SET_ANGLES frame decoded and
answered, per STATE built; median time of each (us); decode throughput. Prints one JSON line.
Argument: the number of repetitions (default 2000).
"""

import gc
import json
import sys
import time

import app
from framing import Crc16, Encoder


class CountingLine:
    def __init__(self):
        self.bytes = 0

    def readinto(self, buf):
        return 0

    def write(self, data):
        self.bytes += len(data)

    def wait(self, ms):
        pass


def frame(enc, t, body):
    p = enc.payload
    p[0] = 1
    p[1] = t
    p[2] = 4
    for k in range(len(body)):
        p[3 + k] = body[k]
    return bytes(enc.frame(3 + len(body)))


def le16(v):
    return bytes((v & 0xFF, (v >> 8) & 0xFF))


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


def measure(fn, reps):
    """(bytes allocated per call with gc disabled, median us per call)."""
    gc.collect()
    gc.disable()
    a0 = gc.mem_alloc()
    for k in range(reps):
        fn(k)
    alloc = (gc.mem_alloc() - a0) / reps
    gc.enable()
    times = []
    for k in range(reps):
        t0 = time.ticks_us()
        fn(k)
        times.append(time.ticks_diff(time.ticks_us(), t0))
    return alloc, median(times)


def main():
    reps = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    line = CountingLine()
    fw = app.Firmware(line)
    enc = Encoder(Crc16())
    node = fw.node
    for ch in range(node.count):  # 500-2500 us over 20-170 deg, 1 rad/s, pot 200-3900
        body = le16(ch) + bytes((ch,)) + le16(500) + le16(2500) + le16(3491) + le16(29671) + le16(0) \
            + le16(1000) + le16(200) + le16(3900)
        f = frame(enc, 0x20, body)
        fw.decoder.feed(f, len(f), node)
    assert node.flags() & 1, "not configured"
    sets = [frame(enc, 0x10, le16(k) + le16(12000 + k) * node.count) for k in range(64)]
    fw.decoder.feed(sets[0], len(sets[0]), node)
    assert node.target_valid, "SET_ANGLES not applied"
    base = time.ticks_ms()

    def tick(k):
        fw.step(time.ticks_add(base, 4 * k))

    def handle(k):
        f = sets[k & 63]
        fw.decoder.feed(f, len(f), node)

    def state(k):
        node.send_state()

    out = {"reps": reps, "heap_free_after_start": gc.mem_free()}
    out["tick_alloc_bytes"], out["tick_us"] = measure(tick, reps)
    out["set_angles_alloc_bytes"], out["set_angles_us"] = measure(handle, reps)
    out["state_alloc_bytes"], out["state_us"] = measure(state, reps)
    blob = b"".join(sets)
    t0 = time.ticks_us()
    n = 0
    while time.ticks_diff(time.ticks_us(), t0) < 500000:
        fw.decoder.feed(blob, len(blob), node)
        n += 1
    dt = time.ticks_diff(time.ticks_us(), t0) / 1e6
    out["decode_frames_s"] = n * len(sets) / dt
    out["decode_bytes_s"] = n * len(blob) / dt
    print(json.dumps(out))


main()
