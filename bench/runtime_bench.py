"""Runtime benchmark: setpoint latency over Zenoh and the planner service's round trip.

Writes its section ``runtime`` of bench/RESULTS.md (``bench/results_md.update_section``).

1. Setpoint latency, publish -> subscriber, between two processes over loopback TCP. The
   publisher process runs the real ``runtime.streaming.streamer.Streamer`` (wire encoding, pacing) on a
   plan of the 7-cell or the 124-cell vehicle (``subdivided_vehicle(5)``: 43 powered cells =
   43 setpoint keys + 1 elbow key per tick) at 50 and 100 Hz; the subscriber process (this one)
   declares the agents' liveliness tokens and records every sample. The put instant is the
   sample's Zenoh timestamp (the publisher session has timestamping on; same machine, same
   clock): latency = receive time - put time, per message. Also reported: tick latency = the
   arrival of a tick's last message minus its scheduled publish time (t_exec - lead), which adds
   the streamer's wake-up and encoding of the whole tick.
   Baseline in the same run: a raw publisher putting pre-built payloads of the same byte sizes
   on the same keys at the same rate (no wire encoding, no validation); ratio = streamer / raw.
2. Service round trip: ``atugv serve`` in-process (2 workers) and a client session; the door
   request (method ocp, its outcome recorded) and the paper simulation (linear), first request
   separately, then the median of several; baseline: a raw Zenoh get against a queryable that
   replies a payload of the same size at once, and the in-process solve time.

Usage: ``python bench/runtime_bench.py [--ticks-s 5] [--repeats 5] [--no-write]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROOM = [{"vertices": [[-80.0, -80.0], [80.0, -80.0], [80.0, 80.0], [-80.0, 80.0]]}]  # room for the 124-cell vehicle too
TARGET_P99_MS = 5.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------------------------
# Plans.


def make_plan(vehicle: str, rate_hz: float, ticks: int) -> dict[str, Any]:
    """A linear plan of ``vehicle`` ("seven" or "124") at ``rate_hz``, cut to ``ticks`` samples
    (the latency bench needs samples, not a complete manoeuvre)."""
    from planner.api import Planner
    from planner.model.vehicle import subdivided_vehicle
    from planner.request.parse import request_from_table

    req = request_from_table({"vehicle": "seven_cell", "corridor": ROOM,
                              "goal": {"lambda1": 0.9, "lambda2": 0.8, "sigma_r": 0.7, "sigma_d": 0.3, "d": [3.0, 3.0]}})
    if vehicle == "124":
        req = dataclasses.replace(req, vehicle=subdivided_vehicle(5))
    doc = Planner().plan(req, method="linear", rate_hz=rate_hz).plan
    s = doc["samples"]
    if len(s["t"]) < ticks:
        raise SystemExit(f"plan too short: {len(s['t'])} < {ticks} samples")
    s["t"] = s["t"][:ticks]
    for name in ("cells", "cell_velocity", "cell_acceleration", "elbows", "elbow_rates"):
        s[name] = {k: v[:ticks] for k, v in s[name].items()}
    s["q"] = s["q"][:ticks]
    doc["duration"] = s["t"][-1]
    return doc


# ---------------------------------------------------------------------------------------------
# Publisher process.


def publisher_main(args: argparse.Namespace) -> int:
    import zenoh

    from runtime import keys
    from runtime.streaming.outcome import StreamSettings
    from runtime.streaming.schedule import build_schedule
    from runtime.streaming.streamer import Streamer
    from runtime.wire import CellSetpoint, ElbowSetpoints
    from runtime.zenoh_bridge import peer_settings

    doc = make_plan(args.vehicle, args.rate, args.ticks)
    conf = peer_settings(connect=[f"tcp/127.0.0.1:{args.port}"]).to_config()
    conf.insert_json5("timestamping/enabled", "true")
    with zenoh.open(conf) as session:
        print("ready", flush=True)
        sys.stdin.readline()  # the subscriber says go once its subscriptions are in place
        if args.mode == "streamer":
            result = Streamer(session, doc, StreamSettings(start_in=0.3, verify=False, preflight=None)).run()
            print(json.dumps({"published": result.published, "skipped": result.skipped, "t_start": result.t_start}), flush=True)
            sys.stdin.readline()  # keep the session open until the subscriber has everything
            return 0
        # raw baseline: the same keys, the same byte sizes, the same pacing; payloads pre-built
        sched = build_schedule(doc)
        t0 = time.time() + 0.3
        cell_payloads = [CellSetpoint(sched.plan_id, 0, t0, tuple(sched.p[0, c]), tuple(sched.v[0, c]),
                                      tuple(sched.a[0, c])).to_bytes() for c in range(len(sched.cells))]
        elbow_payload = ElbowSetpoints(sched.plan_id, 0, t0, dict(zip(sched.links, sched.elbows[0].tolist(), strict=True))).to_bytes()
        qos = dict(priority=zenoh.Priority.INTERACTIVE_HIGH, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        pubs = [session.declare_publisher(keys.cell_setpoint_key(c), **qos) for c in sched.cells]
        epub = session.declare_publisher(keys.ELBOW_SETPOINTS, **qos)
        deadline = time.monotonic() + 10.0
        while not all(p.matching_status for p in pubs + [epub]) and time.monotonic() < deadline:
            time.sleep(0.01)  # the subscriber's declaration is on its way
        mono_start = time.monotonic() + 0.3
        period = sched.period
        for k in range(len(sched.t)):
            delay = mono_start + k * period - period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for pub, payload in zip(pubs, cell_payloads, strict=True):
                pub.put(payload)
            epub.put(elbow_payload)
        print(json.dumps({"published": len(sched.t), "skipped": 0, "t_start": t0}), flush=True)
        sys.stdin.readline()
        for p in pubs + [epub]:
            p.undeclare()
    return 0


# ---------------------------------------------------------------------------------------------
# Subscriber side (this process).


@dataclasses.dataclass
class LatencyRun:
    vehicle: str
    rate_hz: float
    mode: str
    keys_per_tick: int
    ticks: int
    received: int
    expected: int
    lost: int
    msg_p50_ms: float
    msg_p99_ms: float
    msg_max_ms: float
    tick_p50_ms: float | None
    tick_p99_ms: float | None
    bytes_per_tick: int
    skipped: int


def confirm_arm(session: Any, cells: Any, sample: Any) -> None:
    """Confirm the streamer's Arm for every fake party, as the agents and the gateway do."""
    from runtime import keys
    from runtime.wire import AgentState, Arm, GatewayState, GatewayStatus, Mode

    arm = Arm.from_bytes(sample.payload.to_bytes())
    for c in cells:
        session.put(keys.agent_state_key(c), AgentState(time.time(), c, Mode.ARMED, arm.plan_id, -1, (0.0, 0.0), None, 0, 0,
                                                        arm_t=arm.t).to_bytes())
    session.put(keys.GATEWAY_STATUS, GatewayStatus(time.time(), GatewayState.ARMED, "armed", arm.plan_id, arm_t=arm.t).to_bytes())


def latency_run(vehicle: str, rate_hz: float, mode: str, ticks: int) -> LatencyRun:

    from planner.model.vehicle import load_vehicle, subdivided_vehicle
    from runtime import keys
    from runtime.zenoh_bridge import open_session, peer_settings

    powered_ids = (load_vehicle("seven_cell") if vehicle == "seven" else subdivided_vehicle(5)).powered_ids
    powered = len(powered_ids)
    port = free_port()
    records: list[tuple[float, float, str, bytes]] = []
    lock = threading.Lock()
    expected = ticks * (powered + 1)
    done = threading.Event()

    def on_sample(sample: Any) -> None:
        now = time.time()
        put = sample.timestamp.get_time().timestamp() if sample.timestamp is not None else float("nan")
        with lock:
            records.append((now, put, str(sample.key_expr), sample.payload.to_bytes()))
            if len(records) >= expected:
                done.set()

    with open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as session:
        # subscriber first: a publisher that sees the tokens also knows the subscription
        sub = session.declare_subscriber(keys.PREFIX + "/setpoint/**", on_sample)
        tokens = [session.liveliness().declare_token(keys.alive_agent_key(c)) for c in powered_ids]
        tokens.append(session.liveliness().declare_token(keys.ALIVE_GATEWAY))
        arm_echo = session.declare_subscriber(keys.CONTROL_ARM, lambda sample: confirm_arm(session, powered_ids, sample))
        proc = subprocess.Popen(
            [sys.executable, __file__, "--publisher", "--port", str(port), "--vehicle", vehicle, "--rate", str(rate_hz),
             "--ticks", str(ticks), "--mode", mode],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
        )
        try:
            assert proc.stdout.readline().strip() == "ready"
            proc.stdin.write("go\n")
            proc.stdin.flush()
            summary = json.loads(proc.stdout.readline())
            done.wait(5)
            proc.stdin.write("bye\n")
            proc.stdin.flush()
            proc.wait(60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        sub.undeclare()
        arm_echo.undeclare()
        for t in tokens:
            t.undeclare()

    with lock:
        recs = list(records)
    lat = np.array([(r - p) * 1e3 for r, p, _, _ in recs])
    tick_lat: list[float] = []
    bytes_per_tick = 0
    if mode == "streamer":
        period = 1.0 / rate_hz
        last: dict[int, tuple[float, float]] = {}
        for r, _, _key, payload in recs:
            msg = json.loads(payload)
            seq, t_exec = msg["seq"], msg["t_exec"]
            prev = last.get(seq)
            if prev is None or r > prev[0]:
                last[seq] = (r, t_exec - period)
        tick_lat = [(r - sched) * 1e3 for r, sched in last.values()]
    by_key_size: dict[str, int] = {}
    for _, _, key, payload in recs:
        by_key_size.setdefault(key, len(payload))
    bytes_per_tick = sum(by_key_size.values())
    return LatencyRun(
        vehicle, rate_hz, mode, powered + 1, ticks, len(recs), expected,
        expected - len(recs) - int(summary["skipped"]) * (powered + 1),
        float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), float(lat.max()),
        float(np.percentile(tick_lat, 50)) if tick_lat else None,
        float(np.percentile(tick_lat, 99)) if tick_lat else None,
        bytes_per_tick, int(summary["skipped"]),
    )


# ---------------------------------------------------------------------------------------------
# Service round trip.


def service_round_trips(repeats: int, ocp_repeats: int) -> list[dict[str, Any]]:
    import tempfile

    from planner.api import Planner
    from planner.formats.schema import load_table_file
    from runtime import keys
    from runtime.client import request_plan_bytes, wait_for_service
    from runtime.service.server import PlannerService, ServiceSettings
    from runtime.wire import PlanQuery
    from runtime.zenoh_bridge import open_session, peer_settings

    cases = [("door", "ocp"), ("door", "linear"), ("paper_simulation", "linear")]
    out = []
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp, \
            open_session(peer_settings(listen=[f"tcp/127.0.0.1:{port}"])) as server, \
            open_session(peer_settings(connect=[f"tcp/127.0.0.1:{port}"])) as client:
        t0 = time.perf_counter()
        with PlannerService(server, ServiceSettings(archive=Path(tmp) / "a.sqlite", workers=2)):
            startup = time.perf_counter() - t0
            if not wait_for_service(client, 30):
                raise SystemExit("the service's liveliness token never reached the client session")
            local = Planner()
            for scenario, method in cases:
                table = load_table_file(ROOT / "configs" / "scenarios" / f"{scenario}.toml")
                query = PlanQuery(table, method, 50.0)
                times, outcome, size = [], "", 0
                for _ in range((ocp_repeats if method == "ocp" else repeats) + 1):
                    t = time.perf_counter()
                    try:
                        payload = request_plan_bytes(client, query, timeout=300)
                        outcome, size = "plan", len(payload)
                    except Exception as exc:  # the outcome is a measured fact here, reported as such
                        outcome = f"{type(exc).__name__}: {str(exc)[:90]}"
                    times.append(time.perf_counter() - t)
                # in-process solve (no verification, no transport), same process twice: warm cache
                solve = []
                for _ in range(2):
                    t = time.perf_counter()
                    try:
                        local.plan(table, method=method, rate_hz=50.0)
                    except Exception:
                        pass
                    solve.append(time.perf_counter() - t)
                # raw get of the same size against a trivial queryable
                raw_key = keys.PREFIX + "/bench/raw_reply"
                blob = b"x" * max(size, 100)
                q = server.declare_queryable(raw_key, lambda query, raw_key=raw_key, blob=blob: (query.reply(raw_key, blob), query.drop()))
                raw = []
                for _ in range(repeats + 1):
                    t = time.perf_counter()
                    list(client.get(raw_key, timeout=30))
                    raw.append(time.perf_counter() - t)
                q.undeclare()
                out.append({
                    "case": f"{scenario} ({method})", "outcome": outcome, "bytes": size,
                    "first_s": times[0], "median_s": statistics.median(times[1:]),
                    "solve_warm_s": solve[1], "raw_median_s": statistics.median(raw[1:]), "startup_s": startup,
                })
    return out


# ---------------------------------------------------------------------------------------------
# Report.


def render(runs: list[LatencyRun], service: list[dict[str, Any]], ticks_s: float, load0: tuple[float, ...]) -> str:
    lines = [
        "## Runtime (bench/runtime_bench.py)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"zenoh {_zenoh_version()}; {time.strftime('%Y-%m-%d %H:%M')}; load average at start "
        f"{load0[0]:.2f}, at end {os.getloadavg()[0]:.2f} (the machine is shared: other jobs inflate the tails).",
        "",
        f"### Setpoint latency, publish -> subscriber (two processes, loopback TCP, {ticks_s:g} s per run)",
        "",
        "Per message: receive time minus the put instant (Zenoh timestamp of the publisher session). "
        "Tick: arrival of a tick's last message minus its scheduled publish time (t_exec - one period). "
        "Baseline `raw`: pre-built payloads of the same sizes on the same keys at the same rate. "
        "Both use the streamer's QoS (INTERACTIVE_HIGH, express, blocking congestion control).",
        "",
        "| vehicle | rate | keys/tick | bytes/tick | mode | received | ticks skipped | lost msgs | msg p50 ms | msg p99 ms | msg max ms | tick p50 ms | tick p99 ms | p99 / raw p99 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    raw = {(r.vehicle, r.rate_hz): r for r in runs if r.mode == "raw"}
    for r in runs:
        ratio = ""
        if r.mode == "streamer" and (r.vehicle, r.rate_hz) in raw:
            ratio = f"{r.msg_p99_ms / raw[(r.vehicle, r.rate_hz)].msg_p99_ms:.2f}"
        tick = (f"{r.tick_p50_ms:.2f} | {r.tick_p99_ms:.2f}" if r.tick_p50_ms is not None else "– | –")
        name = "7-cell" if r.vehicle == "seven" else "124-cell"
        lines.append(f"| {name} | {r.rate_hz:g} Hz | {r.keys_per_tick} | {r.bytes_per_tick} | {r.mode} | "
                     f"{r.received}/{r.expected} | {r.skipped} | {r.lost} | {r.msg_p50_ms:.3f} | {r.msg_p99_ms:.3f} | {r.msg_max_ms:.2f} | {tick} | {ratio} |")
    target = [r for r in runs if r.mode == "streamer" and r.vehicle == "124" and r.rate_hz == 100]
    if target:
        t = target[0]
        verdict = "met" if t.msg_p99_ms < TARGET_P99_MS else "NOT met"
        tick_verdict = ("met" if t.tick_p99_ms is not None and t.tick_p99_ms < TARGET_P99_MS else "NOT met")
        lines += ["", f"Target p99 < {TARGET_P99_MS:g} ms at 100 Hz for 124 cells: per message {t.msg_p99_ms:.3f} ms "
                      f"({verdict}); per tick (all 44 keys, incl. encoding and wake-up) {t.tick_p99_ms:.2f} ms ({tick_verdict})."]
    lines += [
        "",
        "### Planner service round trip (in-process service, 2 spawn workers, client session on loopback)",
        "",
        "| request | outcome | reply bytes | first s | median s (of the rest) | warm in-process solve s | raw get same size s | median / raw get |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in service:
        lines.append(f"| {s['case']} | {s['outcome']} | {s['bytes']} | {s['first_s']:.3f} | {s['median_s']:.3f} | "
                     f"{s['solve_warm_s']:.3f} | {s['raw_median_s']:.4f} | {s['median_s'] / s['raw_median_s']:.0f} |")
    if service:
        lines += ["", f"Service start-up (spawn + warm {2} workers): {service[0]['startup_s']:.2f} s. "
                      "The median excludes the first request; the service's extra over the solve is the "
                      "verification, JSON encoding in the worker, the pipe back, the SQLite insert and the transfer."]
    return "\n".join(lines) + "\n"


def _zenoh_version() -> str:
    try:
        from importlib.metadata import version

        return version("eclipse-zenoh")
    except Exception:
        return "?"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--vehicle", choices=("seven", "124"), help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--ticks", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--mode", choices=("streamer", "raw"), help=argparse.SUPPRESS)
    ap.add_argument("--ticks-s", type=float, default=5.0, help="seconds streamed per latency run (default 5)")
    ap.add_argument("--repeats", type=int, default=5, help="service requests after the first (default 5)")
    ap.add_argument("--ocp-repeats", type=int, default=2, help="for the ocp request (slow) (default 2)")
    ap.add_argument("--no-write", action="store_true", help="print, do not update bench/RESULTS.md")
    args = ap.parse_args()
    if args.publisher:
        return publisher_main(args)
    load0 = os.getloadavg()
    runs = []
    for vehicle in ("seven", "124"):
        for rate in (50.0, 100.0):
            for mode in ("raw", "streamer"):
                r = latency_run(vehicle, rate, mode, int(round(args.ticks_s * rate)))
                print(f"{vehicle:>5} {rate:5.0f} Hz {mode:8}: msg p50 {r.msg_p50_ms:.3f} p99 {r.msg_p99_ms:.3f} ms, "
                      f"tick p99 {r.tick_p99_ms if r.tick_p99_ms is None else round(r.tick_p99_ms, 3)} ms, "
                      f"{r.received}/{r.expected}", flush=True)
                runs.append(r)
    service = service_round_trips(args.repeats, args.ocp_repeats)
    for s in service:
        print(s, flush=True)
    md = render(runs, service, args.ticks_s, load0)
    print(md)
    if not args.no_write:
        sys.path.insert(0, str(ROOT / "bench"))
        from results_md import update_section

        update_section("runtime", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
