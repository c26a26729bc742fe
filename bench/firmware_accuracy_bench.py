"""Accuracy of a node's settled angles: the MicroPython firmware on its board stand-in and the
CPython model (the same board, ``BoardPhysics`` defaults), over the whole calibrated range.

For each target the node is commanded there, waited for until STATE no longer says MOVING, and
the next ``--states`` STATEs are read: their error against the target is the accuracy the host
sees. Run once with the calibration of the pot (the shipped adc band 200..3900) and once with
the ADC's full scale (0..4095) sent instead. Writes the ``firmware_accuracy`` section of
bench/RESULTS.md. ``python bench/firmware_accuracy_bench.py [--states 25]``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import serial

from firmware_iface.codec import StreamDecoder, encode_packet
from firmware_iface.emulator import SocketEmulator
from firmware_iface.firmware_model import FirmwareNode
from firmware_iface.messages import Ack, Heartbeat, Packet, SetAngles, State
from firmware_iface.micropython_emulator import MicroPythonEmulator
from firmware_iface.protocol import StatusFlag
from firmware_iface.testing import default_calibrations

NODE = 4
TARGETS_DEG = [25.0 + 10.0 * k for k in range(15)]  # channel 0; channel 1 the reverse sweep


class Line:
    """Raw frames to one node, STATEs and replies back (bounded waits)."""

    def __init__(self, url: str) -> None:
        self.port = serial.serial_for_url(url, timeout=0.01)
        self.decoder = StreamDecoder()
        self.replies: list = []
        self.states: list[State] = []
        self.port.write(b"\x00")

    def pump(self) -> None:
        for item in self.decoder.feed(self.port.read(4096)):
            if isinstance(item, Packet) and isinstance(item.message, State):
                self.states.append(item.message)
            else:
                self.replies.append(item)

    def request(self, packet: Packet, timeout: float = 2.0):
        self.port.write(encode_packet(packet))
        deadline = time.monotonic() + timeout
        while not self.replies:
            if time.monotonic() > deadline:
                raise RuntimeError(f"no reply to {packet}")
            self.pump()
        return self.replies.pop(0)

    def next_state(self, timeout: float = 2.0) -> State:
        self.port.write(encode_packet(Packet(NODE, Heartbeat())))
        seen = len(self.states)
        deadline = time.monotonic() + timeout
        while len(self.states) == seen:
            if time.monotonic() > deadline:
                raise RuntimeError("no STATE")
            self.pump()
        return self.states[-1]


def sweep(kind: str, adc: tuple[int, int], states: int) -> list[list[float]]:
    """Errors (deg) of the settled STATE angles, one list per target and channel."""
    cals = [replace(c, adc_min=adc[0], adc_max=adc[1]) for c in default_calibrations(2, rate_limit_rad_s=5.0)]
    emu = (SocketEmulator(FirmwareNode(NODE, 2, seed=1)) if kind == "model"
           else MicroPythonEmulator(FirmwareNode(NODE, 2), direct=True)).start()
    line = Line(emu.path)
    errors: list[list[float]] = []
    try:
        for ch, cal in enumerate(cals):
            assert line.request(Packet(NODE, cal.to_config(ch, ch))).message == Ack(0x20, ch)
        for seq, t0 in enumerate(TARGETS_DEG, start=1):
            target = (math.radians(t0), math.radians(TARGETS_DEG[-seq]))
            assert line.request(Packet(NODE, SetAngles.from_rad(seq, target))).message == Ack(0x10, seq)
            deadline = time.monotonic() + 10.0
            while True:
                s = line.next_state()
                if s.seq == seq and not s.flags & StatusFlag.MOVING:
                    break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{kind}: target {seq} still moving after 10 s")
            rows: list[list[float]] = [[], []]
            for _ in range(states):
                s = line.next_state()
                for row, a, t in zip(rows, s.angles_rad, target, strict=True):
                    row.append(math.degrees(a - t))
            errors += rows
    finally:
        line.port.close()
        emu.stop()
    return errors


def _row(kind: str, band: str, per_target: list[list[float]]) -> str:
    errors = [e for row in per_target for e in row]
    mags = sorted(abs(e) for e in errors)
    p99 = mags[min(len(mags) - 1, int(0.99 * len(mags)))]
    worst_mean = max(abs(statistics.fmean(row)) for row in per_target)
    return (f"| {kind} | {band} | {len(errors)} | {statistics.fmean(errors):+.3f} | {statistics.pstdev(errors):.3f} "
            f"| {p99:.2f} | {mags[-1]:.2f} | {worst_mean:.3f} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=25, help="settled STATEs read per target")
    parser.add_argument("--results", default=str(Path(__file__).resolve().parent / "RESULTS.md"))
    args = parser.parse_args(argv)
    rows = []
    for band, adc in (("pot's (200..3900)", (200, 3900)), ("full scale (0..4095)", (0, 4095))):
        for kind in ("micropython", "model"):
            rows.append(_row(kind, band, sweep(kind, adc, args.states)))
    load = os.getloadavg()[0]
    text = "\n".join([
        "## Settled-angle accuracy of a node (`bench/firmware_accuracy_bench.py`)",
        "",
        f"{time.strftime('%Y-%m-%d')}, {platform.machine()} host (2 cores, load average {load:.1f} at the end). "
        f"The firmware on its board stand-in (pot 200..3900 counts over 500..2500 us, 2.8 counts of noise) "
        f"on the direct loopback line, and the CPython model on the same board; 500..2500 us over 20..170 deg. "
        f"Targets {TARGETS_DEG[0]:.0f}..{TARGETS_DEG[-1]:.0f} deg in 10 deg steps (channel 1 the reverse sweep), "
        f"{args.states} STATEs read after each settled (no MOVING); error = STATE angle - target.",
        "",
        "| node | adc band sent | angles | mean error (deg) | std (deg) | p99 abs (deg) | max abs (deg) "
        "| worst mean of one target's STATEs, abs (deg) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
        *rows,
        "",
        "A single STATE's error is the pot's noise and the ADC's 1-count truncation "
        "(150 deg / 3700 counts = 0.041 deg per count); a band that is not the pot's adds an error linear "
        "in the angle (full scale: +3.4 deg at 60 deg, -0.4 deg at 100 deg). Not measured here: the C3's "
        "ADC non-linearity near both ends (firmware/README.md), which only a board shows.",
    ])
    print(text)
    from results_md import update_section

    update_section("firmware_accuracy", text, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
