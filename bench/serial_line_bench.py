"""Serial-line benchmark: SET_ANGLES round trips to emulated nodes on a pty and on loopback TCP.

Writes its section ``serial-lines`` of bench/RESULTS.md (``bench/results_md.update_section``).

Three emulated nodes (the seven-cell map) and their ``NodeDriver``s in one process, as in
``atugv gateway --emulate``; every 20 ms one SET_ANGLES per node, each waiting for its ACK (the
gateway's loop). Reported per line (``pty``: ``PtyEmulator`` on a pseudo-terminal, ``tcp``:
``SocketEmulator`` through pyserial's ``socket://``) and condition: the median, p99 and max round
trip, and how many requests failed (no ACK within the driver's 4 x 50 ms: a gateway fault).
Conditions, one after the other in the same run:

- ``idle``: nothing else running;
- ``busy``: two processes spinning at normal priority (both cores busy);
- ``busy+demo``: the same, plus ``atugv demo paper_simulation --method linear`` running beside
  (what stalled ptys in the door demo: the pty's kernel worker is starved, not this process).

Usage: ``python bench/serial_line_bench.py [--seconds 10] [--no-write]``.
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from results_md import update_section  # noqa: E402

from firmware_iface.driver import NodeDriver  # noqa: E402
from firmware_iface.emulator import PtyEmulator, SocketEmulator  # noqa: E402
from firmware_iface.errors import FirmwareError  # noqa: E402
from firmware_iface.firmware_model import FirmwareNode  # noqa: E402
from firmware_iface.serial_port import serial_factory  # noqa: E402
from firmware_iface.servo_map import load_servo_map  # noqa: E402

SERVO_MAP = ROOT / "configs" / "servo_map.toml"


def round_trips(line: str, seconds: float) -> tuple[list[float], int]:
    """Round trips (s) and failed requests over ``seconds`` of 50 Hz SET_ANGLES to every node."""
    smap = load_servo_map(SERVO_MAP, "seven_cell")
    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="atugv-bench-")))
        drivers = {}
        for n in smap.nodes:
            node = FirmwareNode(n, len(smap.channels(n)), seed=n)
            emu = PtyEmulator(str(tmp / f"tty{n}"), node) if line == "pty" else SocketEmulator(node)
            stack.enter_context(emu)
            drivers[n] = stack.enter_context(NodeDriver(serial_factory(emu.path), n, smap.calibrations(n)))
        for d in drivers.values():
            if not d.wait_connected(5):
                raise RuntimeError(f"{line}: node {d.node_id} did not connect")
            d.handshake()
        rtts: list[float] = []
        failed = 0
        t_next = time.monotonic()
        t_end = t_next + seconds
        while t_next < t_end:
            for n, d in drivers.items():
                t0 = time.monotonic()
                try:
                    d.set_angles([1.5] * len(smap.channels(n)))
                    rtts.append(time.monotonic() - t0)
                except FirmwareError:
                    failed += 1
            t_next += 0.02
            time.sleep(max(0.0, t_next - time.monotonic()))
    return rtts, failed


@contextlib.contextmanager
def condition(name: str, out: Path):
    spinners: list[subprocess.Popen] = []
    demo = None
    if name in ("busy", "busy+demo"):
        spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    if name == "busy+demo":
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        demo = subprocess.Popen([sys.executable, "-m", "atugv_cli", "demo", "paper_simulation", "--method", "linear",
                                 "-o", str(out), "--listen", f"tcp/127.0.0.1:{port}"],
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        assert demo.stderr is not None
        for text in demo.stderr:  # measure while it streams
            if "streaming plan" in text:
                break
    try:
        yield
    finally:
        if demo is not None:
            demo.terminate()
            demo.wait(60)
        for p in spinners:
            p.kill()
            p.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="atugv-bench-demo-") as tmp:
        for k, cond in enumerate(("idle", "busy", "busy+demo")):
            for line in ("pty", "tcp"):
                with condition(cond, Path(tmp) / f"run{k}{line}"):
                    rtts, failed = round_trips(line, args.seconds)
                rtts.sort()
                rows.append((cond, line, statistics.median(rtts) * 1e3, rtts[int(0.99 * len(rtts))] * 1e3,
                             rtts[-1] * 1e3, len(rtts) + failed, failed))
                print(f"{cond:10s} {line}: median {rows[-1][2]:.2f} ms, p99 {rows[-1][3]:.2f} ms, "
                      f"max {rows[-1][4]:.1f} ms, failed {failed}/{rows[-1][5]}", flush=True)
    lines = [
        "## Emulated serial lines (`bench/serial_line_bench.py`)",
        "",
        f"{platform.processor() or platform.machine()}, {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}; three emulated nodes and their drivers in one process, SET_ANGLES to "
        f"each at 50 Hz for {args.seconds:g} s, each waiting for its ACK. Failed = no ACK within 4 x 50 ms "
        "(the gateway would fault). busy = two spinning processes; busy+demo = the same plus "
        "`atugv demo paper_simulation --method linear` streaming beside.",
        "",
        "| condition | line | median (ms) | p99 (ms) | max (ms) | failed / requests | max tcp / max pty |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, (cond, line, med, p99, mx, n, failed) in enumerate(rows):
        ratio = f"{rows[i][4] / rows[i - 1][4]:.3f}" if line == "tcp" else ""
        lines.append(f"| {cond} | {line} | {med:.2f} | {p99:.2f} | {mx:.1f} | {failed} / {n} | {ratio} |")
    lines += ["", "`atugv gateway --emulate` uses the tcp line by default (`--emulate-line pty` for the pty); the "
              "firmware link tests run on both."]
    if not args.no_write:
        print(update_section("serial-lines", "\n".join(lines)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
