"""Benchmark of the elbow-controller codec and of setpoint latency through the servo gateway.

1. Codec throughput (frames/s): ``encode_packet`` and the incremental ``StreamDecoder`` fed in
   64-byte chunks (like serial reads), against a naive baseline decoder measured in the same
   run (``bytes.split(b"\\x00")`` on the whole stream, then COBS + CRC + payload decoding; no
   incremental buffering, no oversize guard). Median of several runs.
2. Setpoint latency (ms): Zenoh ``put`` of an elbow setpoint (due now) -> the emulated node
   applied it, through gateway + pyserial + pty; p50 and p99. Baseline in the same run: the
   driver's ``set_angles`` -> applied, without Zenoh or the gateway.

Writes its section of ``bench/RESULTS.md`` (markers ``codec_bench``), keeping the rest.
Usage: ``python bench/codec_bench.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from cobs import cobs  # noqa: E402

from firmware_iface.codec import StreamDecoder, crc16, decode_payload, encode_packet  # noqa: E402
from firmware_iface.messages import Ack, Packet, SetAngles, State  # noqa: E402
from firmware_iface.protocol import StatusFlag, rad_to_units  # noqa: E402


def naive_decode(stream: bytes) -> list:
    """Baseline: split the whole stream on 0x00, decode each piece."""
    out = []
    for piece in stream.split(b"\x00"):
        if not piece:
            continue
        try:
            raw = cobs.decode(piece)
        except cobs.DecodeError:
            continue
        if len(raw) < 5 or crc16(raw[:-2]) != raw[-2] | (raw[-1] << 8):
            continue
        out.append(decode_payload(raw[:-2]))
    return out


def sample_packets(n: int) -> list[Packet]:
    out = []
    for k in range(n):
        kind = k % 3
        if kind == 0:
            out.append(Packet(4, SetAngles(k & 0xFFFF, (10000 + k % 5000, 20000 - k % 5000))))
        elif kind == 1:
            out.append(Packet(4, State(k & 0xFFFF, StatusFlag.CONFIGURED | StatusFlag.TARGET_VALID,
                                       (10000 + k % 7000, 15000))))
        else:
            out.append(Packet(4, Ack(0x10, k & 0xFFFF)))
    return out


def codec_throughput(n: int, runs: int) -> dict:
    packets = sample_packets(n)
    enc, dec, whole, naive = [], [], [], []
    stream = b""
    for _ in range(runs):
        t = time.perf_counter()
        frames = [encode_packet(p) for p in packets]
        enc.append(n / (time.perf_counter() - t))
        stream = b"".join(frames)
        chunks = [stream[i:i + 64] for i in range(0, len(stream), 64)]
        t = time.perf_counter()
        d = StreamDecoder()
        got = [x for c in chunks for x in d.feed(c)]
        dec.append(n / (time.perf_counter() - t))
        assert got == packets, "decoder lost frames"
        t = time.perf_counter()
        got = StreamDecoder().feed(stream)
        whole.append(n / (time.perf_counter() - t))
        assert got == packets, "decoder lost frames"
        t = time.perf_counter()
        base = naive_decode(stream)
        naive.append(n / (time.perf_counter() - t))
        assert base == packets, "baseline lost frames"
    return {"frames": n, "runs": runs, "bytes_per_frame": len(stream) / n,
            "encode": statistics.median(enc), "decode": statistics.median(dec),
            "whole": statistics.median(whole),
            "naive": statistics.median(naive)}


def percentile(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, max(0, round(q / 100 * (len(values) - 1))))]


def latency(samples: int) -> dict:
    from firmware_iface.driver import NodeDriver
    from firmware_iface.emulator import PtyEmulator
    from firmware_iface.firmware_model import FirmwareNode
    from firmware_iface.serial_port import serial_factory
    from firmware_iface.servo_map import load_servo_map
    from firmware_iface.testing import free_tcp_port
    from runtime import keys
    from runtime.gateway.core import GatewayConfig
    from runtime.gateway.serve import serve_gateway
    from runtime.zenoh_bridge import open_session, peer_settings

    smap = load_servo_map(ROOT / "configs" / "servo_map.toml", "four_cell")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    pace = threading.Event()
    with tempfile.TemporaryDirectory() as tmp:
        emu = PtyEmulator(f"{tmp}/ttyELBOW4", FirmwareNode(4, 2, seed=1)).start()
        drv = NodeDriver(serial_factory(emu.path), 4, smap.calibrations(4)).start()
        stop = threading.Event()
        try:
            assert drv.wait_connected(5)
            # Baseline: driver -> applied, no Zenoh, no gateway.
            direct = []
            for k in range(samples):
                target = (1.2 + 0.001 * (k % 400), 1.6)
                t0 = time.monotonic()
                drv.set_angles(target)
                units = tuple(rad_to_units(a) for a in target)
                assert emu.wait_for(lambda n, units=units: n.applied and n.applied[-1].targets == units, 2)
                direct.append((emu.call(lambda n: n.applied[-1].t) - t0) * 1e3)
                pace.wait(0.005)
            with open_session(peer_settings(listen=[endpoint])) as gw_s, \
                    open_session(peer_settings(connect=[endpoint])) as pub_s:
                statuses: list[str] = []
                cond = threading.Condition()

                def on_status(sample) -> None:
                    with cond:
                        statuses.append(json.loads(sample.payload.to_bytes())["state"])
                        cond.notify_all()

                sub = pub_s.declare_subscriber(keys.GATEWAY_STATUS, on_status)
                thread = threading.Thread(target=serve_gateway, args=(gw_s, smap, {4: drv}, stop),
                                          kwargs=dict(config=GatewayConfig()), daemon=True)
                thread.start()
                with cond:
                    assert cond.wait_for(lambda: "idle" in statuses, 10), statuses
                pub_s.put(keys.CONTROL_ARM, json.dumps({"plan_id": "bench", "t_start": time.time()}))
                with cond:
                    assert cond.wait_for(lambda: "armed" in statuses, 10), statuses
                pub = pub_s.declare_publisher(keys.ELBOW_SETPOINTS)
                sent: dict[tuple[int, int], float] = {}
                for k in range(samples):
                    angles = {"4-1": 1.2 + 0.0011 * k, "4-2": 1.7 - 0.0009 * k}
                    units = (rad_to_units(angles["4-1"]), rad_to_units(angles["4-2"]))
                    payload = json.dumps({"plan_id": "bench", "seq": k, "t_exec": time.time(),
                                          "angles": angles})
                    sent[units] = time.monotonic()
                    pub.put(payload)
                    pace.wait(0.02)  # the 50 Hz stream
                last = (rad_to_units(1.2 + 0.0011 * (samples - 1)), rad_to_units(1.7 - 0.0009 * (samples - 1)))
                assert emu.wait_for(lambda n: any(a.targets == last for a in n.applied), 5)
                applied = emu.call(lambda n: list(n.applied))
                via = [(a.t - sent[a.targets]) * 1e3 for a in applied if a.targets in sent]
                stop.set()
                thread.join(timeout=10)
                pub.undeclare()
                sub.undeclare()
        finally:
            stop.set()
            drv.close()
            emu.stop()
    return {"samples": samples, "received": len(via),
            "p50": percentile(via, 50), "p99": percentile(via, 99),
            "direct_p50": percentile(direct, 50), "direct_p99": percentile(direct, 99)}


def render(codec: dict, lat: dict) -> str:
    return "\n".join([
        "## Elbow-controller codec and gateway latency (`bench/codec_bench.py`)",
        "",
        f"Machine: {platform.machine()}, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d')}. Frames: mix of SET_ANGLES/STATE/ACK, 2 channels, "
        f"{codec['bytes_per_frame']:.1f} wire bytes each.",
        "",
        f"Codec throughput, median of {codec['runs']} runs of {codec['frames']} frames:",
        "",
        "| operation | frames/s | vs naive split decoder |",
        "|---|---:|---:|",
        f"| encode (`encode_packet`) | {codec['encode']:,.0f} | |",
        f"| decode, incremental `StreamDecoder`, 64-byte reads | {codec['decode']:,.0f} | "
        f"{codec['decode'] / codec['naive']:.2f}x |",
        f"| decode, incremental `StreamDecoder`, whole stream in one feed | {codec['whole']:,.0f} | "
        f"{codec['whole'] / codec['naive']:.2f}x |",
        f"| decode, naive `bytes.split` baseline (whole stream) | {codec['naive']:,.0f} | 1.00x |",
        "",
        f"Setpoint latency, {lat['received']} of {lat['samples']} setpoints at 50 Hz "
        "(Zenoh put -> emulated node applied; loopback TCP, pty, one process):",
        "",
        "| path | p50 (ms) | p99 (ms) |",
        "|---|---:|---:|",
        f"| Zenoh -> gateway -> driver -> pty -> node | {lat['p50']:.2f} | {lat['p99']:.2f} |",
        f"| baseline: driver `set_angles` -> pty -> node | {lat['direct_p50']:.2f} | "
        f"{lat['direct_p99']:.2f} |",
        "",
        "A pty has no baud-rate limit: on a real 115200-baud UART add about 1.1 ms per 13-byte "
        "SET_ANGLES frame.",
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and samples")
    parser.add_argument("--results", default=str(Path(__file__).resolve().parent / "RESULTS.md"))
    args = parser.parse_args(argv)
    codec = codec_throughput(5_000 if args.quick else 30_000, 3 if args.quick else 7)
    lat = latency(50 if args.quick else 300)
    text = render(codec, lat)
    print(text)
    from results_md import update_section

    update_section("codec_bench", text, args.results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
