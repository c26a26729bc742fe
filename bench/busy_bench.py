"""The closed loop on a busy ground station: door runs beside the observers and busy loops.

Writes its section ``busy`` of bench/RESULTS.md (``bench/results_md.update_section``).

A rig of processes as an operator starts it (docs/runtime.md, walkthrough): ``atugv sim``
(door), one ``atugv agent`` per powered cell of the seven-cell vehicle, ``atugv gateway
--emulate``; the plan is made by ``atugv plan configs/scenarios/door.toml``. Each run resets
the simulator to the door's start and streams the plan with an ``atugv stream`` process.

Two phases in the same run of this script, the same number of door runs each:

- ``baseline``: the rig and the streams only;
- ``loaded``: beside them ``atugv view`` with a Foxglove WebSocket client subscribed to every
  scene topic (a child process, ``--ws-client``), ``atugv record`` and two busy loops (processes
  spinning at nice 0, one per core).

Per run: the streamer's outcome (its exit line), ticks published and skipped, the setpoints
the agents dropped as late, the **tick lateness** — for every tick, the put instant of its last
cell setpoint (the Zenoh timestamp of the streamer's session, same clock) minus its scheduled
publish time ``t_exec - lead`` — p50/p99/max, the agents' command gaps (p99, max; the loop's
own period is 20 ms) and the longest motion-capture gap. For the loaded phase also the CPU
share of every process (utime + stime over the phase's wall time) and the load average.

Usage: ``python bench/busy_bench.py [--runs 10] [--no-write]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VEHICLE = "seven_cell"
POWERED = (1, 2, 3, 4)
CELLS = (1, 2, 3, 4, 5, 6, 7)
LEAD_S = 0.02  # the streamer's default lead: one period of the plan's 50 Hz
DIAG = False  # --stream-diag
VARIANTS = tuple(os.environ.get("BUSY_VARIANTS", "as-is,obs+10,rt-10,rt-10+obs+10").split(","))  # the experiment phase: niceness of observers / real-time side
OUTCOME_RE = re.compile(r"atugv stream: (\w+): plan (\w+), (\d+) ticks published, (\d+) skipped(?:: (.*))?")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(*argv: str) -> list[str]:
    return [sys.executable, "-m", "atugv_cli", *argv]


def cpu_seconds(pid: int) -> float:
    """utime + stime (s) of a process and its reaped children so far."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # fields 14, 15 of stat (after pid and comm)


class Children:
    """Named child processes with their output in a log folder; all stopped at the end."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def spawn(self, name: str, argv: list[str], **kw: Any) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "wb")
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT, **kw)
        log.close()
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.log_dir / f"{name}.log").read_text(errors="replace")

    def check(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise SystemExit(f"child {name} exited with {p.returncode}: {self.log(name)[-600:]}")

    def stop(self, names: list[str]) -> None:
        for n in names:
            p = self.procs.get(n)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for n in names:
            p = self.procs.pop(n, None)
            if p is None:
                continue
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class Traffic:
    """What the rig says, recorded by this process: setpoint put instants, commands, poses, states."""

    def __init__(self, session: Any) -> None:
        self.lock = threading.Condition()
        self.setpoints: list[tuple[str, float, float, int]] = []  # (plan id, put time, t_exec, seq) of cell 1..4
        self.cmds: dict[int, list[float]] = {c: [] for c in POWERED}  # command stamps (the agent's clock at its step)
        self.mocap: list[float] = []  # cell 1's motion-capture stamps
        self.states: dict[int, Any] = {}
        self.deadman: list[Any] = []  # agent states entering deadman from tracking
        self.subs = [
            session.declare_subscriber("atugv/setpoint/cell/*", self._on_setpoint),
            session.declare_subscriber("atugv/sim/cmd/*", self._on_cmd),
            session.declare_subscriber("atugv/mocap/cell/1", self._on_mocap),
            session.declare_subscriber("atugv/state/agent/*", self._on_state),
        ]

    def _on_setpoint(self, s: Any) -> None:
        msg = json.loads(s.payload.to_bytes())
        put = s.timestamp.get_time().timestamp() if s.timestamp is not None else float("nan")
        with self.lock:
            self.setpoints.append((msg["plan_id"], put, msg["t_exec"], msg["seq"]))

    def _on_cmd(self, s: Any) -> None:
        c = int(str(s.key_expr).rsplit("/", 1)[1])
        t = json.loads(s.payload.to_bytes())["t"]
        with self.lock:
            self.cmds[c].append(t)

    def _on_mocap(self, s: Any) -> None:
        t = json.loads(s.payload.to_bytes())["t"]
        with self.lock:
            self.mocap.append(t)

    def _on_state(self, s: Any) -> None:
        from runtime.wire import AgentState

        st = AgentState.from_bytes(s.payload.to_bytes())
        with self.lock:
            if st.mode.value == "deadman" and self.states.get(st.cell) is not None and self.states[st.cell].mode.value == "tracking":
                self.deadman.append(st)
            self.states[st.cell] = st
            self.lock.notify_all()

    def wait(self, pred: Any, timeout: float) -> bool:
        with self.lock:
            return self.lock.wait_for(pred, timeout)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


@dataclass
class Run:
    phase: str
    index: int
    outcome: str
    message: str
    published: int
    skipped: int
    dropped: int  # setpoints the agents dropped as late during the run
    tick_p50_ms: float
    tick_p99_ms: float
    tick_max_ms: float
    cmd_gap_p99_ms: float
    cmd_gap_max_ms: float
    mocap_gap_max_ms: float
    load1: float
    extra: dict[str, Any] = field(default_factory=dict)


def _gaps_ms(stamps: list[float], t0: float, t1: float) -> np.ndarray:
    t = np.array(sorted(x for x in stamps if t0 <= x <= t1))
    return np.diff(t) * 1e3 if t.size > 1 else np.zeros(1)


def schedstat(pid: int) -> tuple[int, int, int]:
    """(CPU ns, ns waiting on a run queue, time slices) of every thread of ``pid`` so far."""
    out = [0, 0, 0]
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return (0, 0, 0)
    for tid in tids:
        try:
            vals = Path(f"/proc/{pid}/task/{tid}/schedstat").read_text().split()
        except OSError:
            continue
        for i in range(3):
            out[i] += int(vals[i])
    return out[0], out[1], out[2]


def renice_all(pid: int, nice: int) -> None:
    """Set the niceness of every thread of ``pid`` (setpriority on a pid changes one thread only)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except (OSError, ValueError):
            pass


def wait_per_slice_ms(a: tuple[int, int, int], b: tuple[int, int, int]) -> float:
    """Mean run-queue wait per time slice (ms) between two ``schedstat`` samples."""
    slices = b[2] - a[2]
    return (b[1] - a[1]) / slices / 1e6 if slices > 0 else float("nan")


def one_run(phase: str, index: int, plan_file: Path, plan_id: str, conf: Path, traffic: Traffic, session: Any,
            children: Children, stream_prefix: tuple[str, ...] = ()) -> Run:
    from runtime.sim import request_reset, reset_pose_of

    request_reset(session, reset_pose_of("door"))
    # the agents hear the reset poses (pre-flight compares them with the plan's start)
    t_reset = time.time()
    traffic.wait(lambda: all(c in traffic.states and traffic.states[c].t > t_reset + 0.3 for c in POWERED), 20.0)
    with traffic.lock:
        dropped0 = {c: traffic.states[c].dropped for c in POWERED}
        n_sp = len(traffic.setpoints)
        n_dm = len(traffic.deadman)
    t0 = time.time()
    rig0 = {n: schedstat(p.pid) for n, p in children.procs.items()}
    argv = cli("stream", str(plan_file), "--config", str(conf))
    if DIAG:
        argv = [sys.executable, str(Path(__file__).resolve()), "--stream-diag-child", str(plan_file), "--config", str(conf)]
    proc = subprocess.Popen([*stream_prefix, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    samples: list[tuple[int, int, int]] = []
    sampler = threading.Thread(target=lambda: _sample_until_exit(proc, samples), daemon=True)
    sampler.start()
    text, _ = proc.communicate(timeout=120)
    sampler.join()
    t1 = time.time()
    waits = {n: wait_per_slice_ms(rig0[n], schedstat(p.pid)) for n, p in children.procs.items() if n in rig0}
    if len(samples) >= 2:
        waits["stream"] = wait_per_slice_ms(samples[0], samples[-1])
    lines = text.strip().splitlines()
    diag = next((json.loads(line[5:]) for line in lines if line.startswith("DIAG ")), None)
    if diag is not None:
        waits["diag"] = diag
    m = next((OUTCOME_RE.search(line) for line in reversed(lines) if OUTCOME_RE.search(line)), None)
    if m is None:
        outcome, message, published, skipped = f"exit {proc.returncode}", (lines[-1] if lines else ""), 0, 0
    else:
        outcome, message, published, skipped = m.group(1), m.group(5) or "", int(m.group(3)), int(m.group(4))
    time.sleep(0.5)  # the last states and commands arrive
    with traffic.lock:
        sps = [s for s in traffic.setpoints[n_sp:] if s[0] == plan_id]
        dropped = sum(traffic.states[c].dropped - dropped0[c] for c in POWERED)
        cmds = {c: list(traffic.cmds[c]) for c in POWERED}
        mocap = list(traffic.mocap)
        deadman = [f"cell {st.cell}: pose age {st.pose_age_s}, error {st.error}, seq {st.seq}" for st in traffic.deadman[n_dm:]]
    last_put: dict[int, tuple[float, float]] = {}
    for _pid, put, t_exec, seq in sps:
        prev = last_put.get(seq)
        if prev is None or put > prev[0]:
            last_put[seq] = (put, t_exec - LEAD_S)
    late = np.array([(put - sched) * 1e3 for put, sched in last_put.values()]) if last_put else np.full(1, np.nan)
    gaps = np.concatenate([_gaps_ms(cmds[c], t0, t1) for c in POWERED])
    return Run(phase, index, outcome, message, published, skipped, dropped,
               float(np.percentile(late, 50)), float(np.percentile(late, 99)), float(np.max(late)),
               float(np.percentile(gaps, 99)), float(gaps.max()), float(_gaps_ms(mocap, t0, t1).max()),
               os.getloadavg()[0], {"wait_ms": waits, **({"deadman": deadman} if deadman else {})})


def _sample_until_exit(proc: subprocess.Popen, out: list[tuple[int, int, int]]) -> None:
    """The stream process's schedstat every 0.2 s while it runs (the last one just before it exits)."""
    while proc.poll() is None:
        st = schedstat(proc.pid)
        if st[2]:
            out.append(st)
        time.sleep(0.2)


def write_conf(path: Path, ep: str) -> Path:
    """The stream's Zenoh configuration: the default peer joined to ``ep``, with timestamping on
    (the put instant of every setpoint, for the tick lateness)."""
    path.write_text(json.dumps({
        "mode": "peer", "connect": {"endpoints": [ep]}, "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
        "scouting": {"multicast": {"enabled": False}}, "timestamping": {"enabled": True},
    }))
    return path


def ws_client_main(url: str) -> int:
    """A Foxglove WebSocket client that subscribes to every channel advertised and reads all."""
    import asyncio

    import websockets

    async def main() -> None:
        for _ in range(100):
            try:
                ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=20, max_size=None)
                break
            except OSError:
                await asyncio.sleep(0.2)
        else:
            raise SystemExit(f"no server at {url}")
        async with ws:
            next_id = 1
            while True:
                frame = await ws.recv()
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        subs = [{"id": next_id + i, "channelId": ch["id"]} for i, ch in enumerate(msg["channels"])]
                        next_id += len(subs)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    try:
        asyncio.run(main())
    except (KeyboardInterrupt, websockets.ConnectionClosed):
        pass
    return 0


def stream_diag_main(argv: list[str]) -> int:
    """``atugv stream ARGV`` in this process, timing every setpoint put and every tick's wake-up
    (a diagnosis: is a late tick late because it woke late, or because a put blocked?)."""
    import atugv_cli
    from runtime import streamer as st

    puts: list[float] = []
    wakes: list[float] = []

    class TimedPublisher:
        def __init__(self, pub: Any) -> None:
            self._pub = pub

        def put(self, payload: bytes) -> None:
            t = time.perf_counter()
            self._pub.put(payload)
            puts.append(time.perf_counter() - t)

        def __getattr__(self, name: str) -> Any:
            return getattr(self._pub, name)

    original_run = st.Streamer.run
    original_await = st.Streamer._await_tick

    def run(self: Any, stop_event: Any = None) -> Any:
        real = self.session

        class Session:
            def declare_publisher(self, key: str, **kw: Any) -> Any:
                if "/setpoint/" in key and os.environ.get("BUSY_DIAG_CC"):
                    import zenoh

                    kw["congestion_control"] = getattr(zenoh.CongestionControl, os.environ["BUSY_DIAG_CC"])
                pub = real.declare_publisher(key, **kw)
                return TimedPublisher(pub) if "/setpoint/" in key else pub

            def __getattr__(self, name: str) -> Any:
                return getattr(real, name)

        self.session = Session()
        return original_run(self, stop_event)

    def await_tick(self: Any, mono_exec: float, *a: Any) -> Any:
        out = original_await(self, mono_exec, *a)
        wakes.append(time.monotonic() - (mono_exec - self.lead))
        return out

    st.Streamer.run = run  # type: ignore[method-assign]
    st.Streamer._await_tick = await_tick  # type: ignore[method-assign]
    try:
        return atugv_cli.main(["stream", *argv])
    finally:
        p = np.array(puts or [0.0]) * 1e3
        w = np.array(wakes or [0.0]) * 1e3
        print("DIAG " + json.dumps({"put_p99_ms": float(np.percentile(p, 99)), "put_max_ms": float(p.max()),
                                    "puts_over_5ms": int((p > 5).sum()), "wake_p99_ms": float(np.percentile(w, 99)),
                                    "wake_max_ms": float(w.max()), "wakes_over_10ms": int((w > 10).sum())}), flush=True)


def busy_main() -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    while True:
        pass


def start_rig(children: Children, ep: str, door_vehicle: Path) -> None:
    c = ["--connect", ep]
    children.spawn("sim", cli("sim", "--vehicle", VEHICLE, "--scenario", "door", "--seed", "1", *c))
    for cell in POWERED:
        children.spawn(f"agent{cell}", cli("agent", "--cell", str(cell), "--vehicle", VEHICLE, *c))
    children.spawn("gateway", cli("gateway", "--emulate", "--vehicle", VEHICLE, *c))


def start_load(children: Children, ep: str, tmp: Path, busy: int) -> None:
    port = free_port()
    children.spawn("view", cli("view", "--port", str(port), "--connect", ep))
    children.spawn("ws_client", [sys.executable, str(Path(__file__).resolve()), "--ws-client", f"ws://127.0.0.1:{port}"])
    children.spawn("record", cli("record", "-o", str(tmp / "run.mcap"), "--connect", ep))
    for i in range(busy):
        children.spawn(f"busy{i}", [sys.executable, str(Path(__file__).resolve()), "--busy-loop"])


def wait_ready(session: Any, children: Children, timeout: float = 60.0) -> None:
    from runtime import keys

    want = {keys.alive_agent_key(c) for c in POWERED} | {keys.ALIVE_GATEWAY}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        children.check()
        alive = {str(r.ok.key_expr) for r in session.liveliness().get(keys.ALIVE_PREFIX + "/**", timeout=2.0) if r.ok is not None}
        if want <= alive:
            return
        time.sleep(0.5)
    raise SystemExit(f"rig not ready after {timeout:.0f} s: missing {sorted(want - alive)}")


def bench(runs: int, busy: int, tmp: Path, phases: tuple[str, ...] = ("baseline", "loaded")) -> tuple[list[Run], dict[str, float], dict[str, Any]]:
    from runtime.zenoh_bridge import open_session, peer_settings

    plan_file = tmp / "door.json"
    subprocess.run(cli("plan", "configs/scenarios/door.toml", "-o", str(plan_file)), check=True, cwd=ROOT, capture_output=True)
    plan_id = json.loads(plan_file.read_text())["id"]
    ep = f"tcp/127.0.0.1:{free_port()}"
    conf = write_conf(tmp / "stream.json5", ep)
    (tmp / "logs").mkdir(exist_ok=True)
    children = Children(tmp / "logs")
    out: list[Run] = []
    cpu: dict[str, float] = {}
    info: dict[str, Any] = {"plan_id": plan_id}
    with open_session(peer_settings(listen=[ep])) as session:
        traffic = Traffic(session)
        try:
            start_rig(children, ep, plan_file)
            wait_ready(session, children)
            for phase in phases:
                if phase != "baseline" and "view" not in children.procs:
                    start_load(children, ep, tmp, busy)
                    time.sleep(3.0)  # the observers join and the view's client subscribes
                cpu0 = {n: cpu_seconds(p.pid) for n, p in children.procs.items()}
                w0 = time.monotonic()
                for i in range(runs):
                    children.check()
                    prefix: tuple[str, ...] = ()
                    name = phase
                    if phase == "experiment":
                        variant = VARIANTS[i % len(VARIANTS)]
                        name = f"experiment/{variant}"
                        for n, p in children.procs.items():
                            rt = n in ("sim", "gateway") or n.startswith("agent")
                            obs = n in ("view", "record")
                            renice_all(p.pid, -10 if rt and "rt" in variant else 10 if obs and "obs" in variant else 0)
                        prefix = ("nice", "-n", "-10") if "rt" in variant else ()
                        cc = next((v[3:] for v in variant.split("+") if v.startswith("cc=")), "")
                        prefix = ("env", f"BUSY_DIAG_CC={cc}", *prefix)
                    r = one_run(name, i, plan_file, plan_id, conf, traffic, session, children, prefix)
                    print(f"{name} {i}: {r.outcome} {r.published}/{r.skipped} dropped {r.dropped} tick p99 {r.tick_p99_ms:.1f} ms "
                          f"max {r.tick_max_ms:.1f}; cmd gap p99 {r.cmd_gap_p99_ms:.1f} max {r.cmd_gap_max_ms:.1f}; "
                          f"mocap gap max {r.mocap_gap_max_ms:.1f}; load {r.load1:.1f} {r.message}\n   wait/slice ms: "
                          + " ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in r.extra.get("wait_ms", {}).items())
                          + (f"\n   deadman: {r.extra['deadman']}" if "deadman" in r.extra else ""), flush=True)
                    out.append(r)
                wall = time.monotonic() - w0
                if phase == "loaded":
                    cpu = {n: (cpu_seconds(p.pid) - cpu0.get(n, 0.0)) / wall * 100 for n, p in children.procs.items()}
            info["record_tail"] = ""
        finally:
            load = [n for n in children.procs if n in ("view", "ws_client", "record") or n.startswith("busy")]
            children.stop(load)
            if "record" in load:
                info["record_tail"] = children.log("record").strip().splitlines()[-1:] if (tmp / "logs/record.log").exists() else ""
            children.stop([n for n in children.procs if n.startswith("agent")])
            children.stop(list(children.procs))
            traffic.close()
    return out, cpu, info


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--phases", default="baseline,loaded", help="which phases, in order (default baseline,loaded)")
    ap.add_argument("--busy", type=int, default=2, help="busy loops in the loaded phase (default 2)")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also write every run as JSON here")
    ap.add_argument("--ws-client", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--busy-loop", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--stream-diag", action="store_true", help="time each stream's puts and wake-ups (a diagnosis)")
    if sys.argv[1:2] == ["--stream-diag-child"]:
        return stream_diag_main(sys.argv[2:])
    args, _ = ap.parse_known_args()
    if args.ws_client:
        return ws_client_main(args.ws_client)
    if args.busy_loop:
        return busy_main()
    global DIAG
    DIAG = args.stream_diag
    with tempfile.TemporaryDirectory(prefix="atugv-busy-") as d:
        runs, cpu, info = bench(args.runs, args.busy, Path(d), tuple(args.phases.split(",")))
    if args.json is not None:
        args.json.write_text(json.dumps({"runs": [r.__dict__ for r in runs], "cpu": cpu, "info": info}, indent=1))
    print(json.dumps(cpu, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
