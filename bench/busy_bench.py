"""The closed loop on a busy ground station: door runs beside the observers and busy loops.

Writes its section ``busy`` of bench/RESULTS.md (``bench/results_md.update_section``).

A rig of processes as an operator starts it (docs/runtime.md, walkthrough): ``atugv sim``
(door), one ``atugv agent`` per powered cell of the seven-cell vehicle, ``atugv gateway
--emulate``; the plan is made by ``atugv plan configs/scenarios/door.toml``. Each run resets
the simulator to the door's start and streams the plan with an ``atugv stream`` process.

Phases in the same run of this script, the same number of door runs each:

- ``baseline``: the rig and the streams only, each command in its own class (runtime/priority.py);
- ``loaded``: beside them ``atugv view`` with a Foxglove WebSocket client subscribed to every
  channel (a child process, ``--ws-client``), ``atugv record`` and two busy loops (processes
  spinning at nice 0), as shipped;
- ``before``: the same load with every process in the normal class at nice 0, as before issue
  20 (the running processes are rescheduled, the stream started with ``--rt-priority 0 --nice
  0``); its runs take turns with the loaded ones, so both see the same background load;
- ``experiment`` (on request): one run per variant of ``BUSY_VARIANTS`` in turn (``VARIANTS``).

The stream runs ``atugv stream``'s own code (``atugv_cli.main``) in a wrapper that times every
setpoint put and every tick's wake-up (``--stream-diag-child``). Per run: the outcome (its exit
line), ticks published and skipped, the setpoints the agents dropped as late, the **tick
lateness** — for every tick, the end of its last setpoint put minus its scheduled publish time
``t_exec - lead`` — p50/p99/max, the longest put, the oldest pose an agent reported holding
(its deadman: 0.3 s), the load average and each process's mean run-queue wait per time slice
(``/proc/<pid>/task/*/schedstat``); the CPU share of every process over the loaded runs.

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
# the experiment phase's variants, one per run in turn: "rt=-10+obs=10+cc=DROP" sets the real-time side's and the
# observers' niceness (renicing the running processes, the stream started under nice) and the setpoints' congestion control
VARIANTS = tuple(os.environ.get("BUSY_VARIANTS", "rt=0+obs=0+cc=BLOCK,rt=rr+obs=10+cc=BLOCK,rt=rr+obs=10+cc=DROP").split(","))
BEFORE = "rt=0+obs=0+cc=BLOCK"  # how the rig ran before issue 20: every process in the normal class at nice 0, blocking setpoints
# baseline and loaded as shipped (each command's own class, runtime/priority.py; loaded restates it, after a "before" run)
PHASE_VARIANT = {"loaded": "rt=rr+obs=10", "before": BEFORE}  # the experiment phase: niceness of observers / real-time side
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
    """What the agents say (their states: mode, dropped setpoints, pose age), recorded by this
    process. Agents publish with dropping congestion control: this observer cannot slow them."""

    def __init__(self, session: Any) -> None:
        self.lock = threading.Condition()
        self.states: dict[int, Any] = {}
        self.pose_ages: list[float] = []  # every pose age (s) reported while tracking
        self.deadman: list[Any] = []  # agent states entering deadman from tracking
        self.subs = [session.declare_subscriber("atugv/state/agent/*", self._on_state)]

    def _on_state(self, s: Any) -> None:
        from runtime.wire import AgentState

        st = AgentState.from_bytes(s.payload.to_bytes())
        with self.lock:
            prev = self.states.get(st.cell)
            if st.mode.value == "deadman" and prev is not None and prev.mode.value == "tracking":
                self.deadman.append(st)
            if st.mode.value in ("tracking", "deadman") and st.pose_age_s is not None:
                self.pose_ages.append(st.pose_age_s)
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
    tick_p50_ms: float  # end of a tick's last put minus its scheduled publish time (t_exec - lead)
    tick_p99_ms: float
    tick_max_ms: float
    put_max_ms: float  # the longest setpoint put
    pose_age_max_ms: float  # the oldest pose an agent reported holding (its deadman: 300 ms)
    load1: float
    extra: dict[str, Any] = field(default_factory=dict)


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


def reschedule_all(pid: int, rt: str) -> None:
    """Every thread of ``pid`` in ``SCHED_RR`` 10 (``rt`` "rr") or the normal class at niceness
    ``int(rt)`` (both are per thread on Linux)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            if rt == "rr":
                os.sched_setscheduler(int(tid), os.SCHED_RR, os.sched_param(10))
            else:
                os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
                os.setpriority(os.PRIO_PROCESS, int(tid), int(rt))
        except (OSError, ValueError):
            pass


def wait_per_slice_ms(a: tuple[int, int, int], b: tuple[int, int, int]) -> float:
    """Mean run-queue wait per time slice (ms) between two ``schedstat`` samples."""
    slices = b[2] - a[2]
    return (b[1] - a[1]) / slices / 1e6 if slices > 0 else float("nan")


def one_run(phase: str, index: int, plan_file: Path, conf: Path, traffic: Traffic, session: Any,
            children: Children, stream_prefix: tuple[str, ...] = (), stream_args: tuple[str, ...] = ()) -> Run:
    """Reset the simulator to the door's start, stream the plan with ``atugv stream`` (its code,
    in a wrapper that times its puts: ``stream_diag_main``), collect what the run did."""
    from runtime.simulator.reset import request_reset, reset_pose_of

    request_reset(session, reset_pose_of("door"))
    # the agents hear the reset poses (pre-flight compares them with the plan's start)
    t_reset = time.time()
    traffic.wait(lambda: all(c in traffic.states and traffic.states[c].t > t_reset + 0.3 for c in POWERED), 20.0)
    with traffic.lock:
        dropped0 = {c: traffic.states[c].dropped for c in POWERED}
        n_dm, n_age = len(traffic.deadman), len(traffic.pose_ages)
    rig0 = {n: schedstat(p.pid) for n, p in children.procs.items()}
    argv = [sys.executable, str(Path(__file__).resolve()), "--stream-diag-child", str(plan_file), "--config", str(conf), *stream_args]
    proc = subprocess.Popen([*stream_prefix, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    samples: list[tuple[int, int, int]] = []
    sampler = threading.Thread(target=lambda: _sample_until_exit(proc, samples), daemon=True)
    sampler.start()
    text, _ = proc.communicate(timeout=120)
    sampler.join()
    waits = {n: wait_per_slice_ms(rig0[n], schedstat(p.pid)) for n, p in children.procs.items() if n in rig0}
    if len(samples) >= 2:
        waits["stream"] = wait_per_slice_ms(samples[0], samples[-1])
    lines = text.strip().splitlines()
    diag: dict[str, Any] = next((json.loads(line[5:]) for line in lines if line.startswith("DIAG ")), {})
    m = next((OUTCOME_RE.search(line) for line in reversed(lines) if OUTCOME_RE.search(line)), None)
    said = [line for line in lines if not line.startswith("DIAG ")]
    if m is None:
        outcome, message, published, skipped = f"exit {proc.returncode}", (said[-1] if said else ""), 0, 0
    else:
        outcome, message, published, skipped = m.group(1), m.group(5) or "", int(m.group(3)), int(m.group(4))
    time.sleep(0.5)  # the last states arrive
    with traffic.lock:
        dropped = sum(traffic.states[c].dropped - dropped0[c] for c in POWERED)
        ages = traffic.pose_ages[n_age:]
        deadman = [f"cell {st.cell}: pose age {st.pose_age_s}, error {st.error}, seq {st.seq}" for st in traffic.deadman[n_dm:]]
    nan = float("nan")
    return Run(phase, index, outcome, message, published, skipped, dropped,
               diag.get("tick_p50_ms", nan), diag.get("tick_p99_ms", nan), diag.get("tick_max_ms", nan),
               diag.get("put_max_ms", nan), max(ages, default=nan) * 1e3, os.getloadavg()[0],
               {"wait_ms": waits, "diag": diag, **({"deadman": deadman} if deadman else {})})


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
    from websockets.typing import Subprotocol

    async def main() -> None:
        for _ in range(600):
            try:
                ws = await websockets.connect(url, subprotocols=[Subprotocol("foxglove.sdk.v1")], open_timeout=20, max_size=None)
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
    from runtime.streaming import streamer as st

    puts: list[float] = []
    wakes: list[float] = []
    target: list[float] = []  # each tick's scheduled publish time (monotonic s)
    done: dict[float, float] = {}  # scheduled publish time -> end of the tick's last put

    class TimedPublisher:
        def __init__(self, pub: Any) -> None:
            self._pub = pub

        def put(self, payload: bytes) -> None:
            t = time.perf_counter()
            self._pub.put(payload)
            puts.append(time.perf_counter() - t)
            if target:
                done[target[-1]] = time.monotonic()  # the tick's last put so far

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
        target.append(mono_exec - self.lead)
        return out

    st.Streamer.run = run  # type: ignore[method-assign]
    st.Streamer._await_tick = await_tick  # type: ignore[method-assign,assignment]
    try:
        return atugv_cli.main(["stream", *argv])
    finally:
        p = np.array(puts or [0.0]) * 1e3
        w = np.array(wakes or [0.0]) * 1e3
        late = np.array([end - t for t, end in done.items()] or [float("nan")]) * 1e3
        print("DIAG " + json.dumps({"tick_p50_ms": float(np.percentile(late, 50)), "tick_p99_ms": float(np.percentile(late, 99)),
                                    "tick_max_ms": float(np.max(late)), "ticks": len(done),"put_p99_ms": float(np.percentile(p, 99)), "put_max_ms": float(p.max()),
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
    children.spawn("view", cli("view", "--view-port", str(port), "--connect", ep))
    deadline = time.monotonic() + 180.0  # at nice 10 beside the busy loops its start-up is slow
    while "serving" not in children.log("view"):
        children.check()
        if time.monotonic() > deadline:
            raise SystemExit(f"atugv view did not start: {children.log('view')[-400:]}")
        time.sleep(0.2)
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


def schedule(phases: tuple[str, ...], runs: int) -> list[tuple[str, list[str]]]:
    """(phase, the name of each of its runs): "loaded" and "before" run in turn, one of each at a
    time, so that both see the same background load."""
    out: list[tuple[str, list[str]]] = []
    for ph in phases:
        if ph == "before" and "loaded" in phases:
            continue
        if ph == "loaded" and "before" in phases:
            out.append(("loaded+before", [n for _ in range(runs) for n in ("loaded", "before")]))
        else:
            out.append((ph, [ph] * runs))
    return out


def apply_variant(children: Children, variant: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Put the running rig and observers in the classes ``variant`` names (``VARIANTS``); the
    stream's command prefix and arguments for it."""
    parts = dict(v.split("=", 1) for v in variant.split("+") if "=" in v)
    rt_class, obs_nice = parts.get("rt", "0"), parts.get("obs", "0")
    for n, p in children.procs.items():
        rt = n in ("sim", "gateway") or n.startswith("agent")
        reschedule_all(p.pid, rt_class if rt else obs_nice if n in ("view", "record") else "0")
    stream_args = ("--rt-priority", "10") if rt_class == "rr" else ("--rt-priority", "0", "--nice", rt_class)
    return ("env", f"BUSY_DIAG_CC={parts.get('cc', '')}"), stream_args


def bench(runs: int, busy: int, tmp: Path, phases: tuple[str, ...] = ("baseline", "loaded", "before")) -> tuple[list[Run], dict[str, dict[str, float]], dict[str, Any]]:
    from runtime.zenoh_bridge import open_session, peer_settings

    plan_file = tmp / "door.json"
    subprocess.run(cli("plan", "configs/scenarios/door.toml", "-o", str(plan_file)), check=True, cwd=ROOT, capture_output=True)
    plan_id = json.loads(plan_file.read_text())["id"]
    ep = f"tcp/127.0.0.1:{free_port()}"
    conf = write_conf(tmp / "stream.json5", ep)
    (tmp / "logs").mkdir(exist_ok=True)
    children = Children(tmp / "logs")
    out: list[Run] = []
    cpu: dict[str, dict[str, float]] = {}
    info: dict[str, Any] = {"plan_id": plan_id}
    with open_session(peer_settings(listen=[ep])) as session:
        traffic = Traffic(session)
        try:
            start_rig(children, ep, plan_file)
            wait_ready(session, children)
            for phase, order in schedule(phases, runs):
                if phase != "baseline" and "view" not in children.procs:
                    start_load(children, ep, tmp, busy)
                    time.sleep(3.0)  # the observers join and the view's client subscribes
                cpu0 = {n: cpu_seconds(p.pid) for n, p in children.procs.items()}
                w0 = time.monotonic()
                for i, name in enumerate(order):
                    children.check()
                    variant = VARIANTS[i % len(VARIANTS)] if phase == "experiment" else PHASE_VARIANT.get(name)
                    name = f"experiment/{variant}" if phase == "experiment" else name
                    prefix, stream_args = apply_variant(children, variant) if variant else ((), ())
                    r = one_run(name, i, plan_file, conf, traffic, session, children, prefix, stream_args)
                    print(f"{name} {i}: {r.outcome} {r.published}/{r.skipped} dropped {r.dropped}; tick p99 {r.tick_p99_ms:.1f} ms "
                          f"max {r.tick_max_ms:.1f}; put max {r.put_max_ms:.1f}; pose age max {r.pose_age_max_ms:.0f} ms; "
                          f"load {r.load1:.1f} {r.message}\n   wait/slice ms: "
                          + " ".join(f"{k} {v:.2f}" for k, v in r.extra["wait_ms"].items())
                          + (f"\n   deadman: {r.extra['deadman']}" if "deadman" in r.extra else ""), flush=True)
                    out.append(r)
                wall = time.monotonic() - w0
                cpu[phase] = {n: (cpu_seconds(p.pid) - cpu0.get(n, 0.0)) / wall * 100 for n, p in children.procs.items()}
                if phase == "loaded+before":
                    cpu["loaded"] = cpu.pop(phase)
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


PHASE_TEXT = {
    "baseline": "the rig and the streams only, as shipped",
    "loaded": "beside them `atugv view` + a WebSocket client, `atugv record`, two busy loops; as shipped",
    "before": "the same load, every process in the normal class at nice 0 (before issue 20); its runs take turns with the loaded ones",
}


def _fmt(x: float, digits: int = 1) -> str:
    return "–" if x != x else f"{x:.{digits}f}"


def render(runs: list[Run], cpu: dict[str, dict[str, float]], busy: int) -> str:
    """The ``busy`` section of bench/RESULTS.md."""
    import platform

    phases = list(dict.fromkeys(r.phase for r in runs))
    lines = [
        "## The closed loop on a busy ground station (`bench/busy_bench.py`)",
        "",
        f"{time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores ({platform.machine()}), Linux {platform.release()}, shared with other "
        "engineers' work (their load is in the load averages). The door plan of `atugv plan configs/scenarios/door.toml` "
        "(seven cells, 1114 ticks at 50 Hz, 22.3 s) streamed by `atugv stream` (its code, in a wrapper that times its setpoint "
        "puts) to `atugv sim`, four `atugv agent` and `atugv gateway --emulate` processes, the simulator reset to the door's "
        f"start before each run; {busy} busy loops are Python processes spinning at nice 0. Tick lateness: the end of a tick's "
        "last setpoint put minus its scheduled publish time (`t_exec` - lead); the agents drop a setpoint more than one "
        "period (20 ms) after its `t_exec` and stop on their deadman after 0.3 s without setpoint or pose.",
        "",
        "| phase | what runs | runs | outcomes | `agent_lost` | tick lateness p99, median of runs (worst) ms | tick max, worst ms "
        "| setpoints dropped by agents | oldest pose an agent held, worst ms | load average (1 min) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for ph in phases:
        rs = [r for r in runs if r.phase == ph]
        outcomes: dict[str, int] = {}
        for r in rs:
            outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
        p99 = [r.tick_p99_ms for r in rs if r.tick_p99_ms == r.tick_p99_ms]
        mx = [r.tick_max_ms for r in rs if r.tick_max_ms == r.tick_max_ms]
        ages = [r.pose_age_max_ms for r in rs if r.pose_age_max_ms == r.pose_age_max_ms]
        loads = [r.load1 for r in rs]
        lines.append(f"| {ph} | {PHASE_TEXT.get(ph, ph.split('/', 1)[-1])} | {len(rs)} | " + ", ".join(f"{k} {v}" for k, v in outcomes.items())
                     + f" | {outcomes.get('agent_lost', 0)} | {_fmt(float(np.median(p99)) if p99 else float('nan'))} "
                     f"({_fmt(max(p99, default=float('nan')))}) | {_fmt(max(mx, default=float('nan')))} | {sum(r.dropped for r in rs)} "
                     f"| {_fmt(max(ages, default=float('nan')), 0)} | {min(loads):.1f}–{max(loads):.1f} |")
    base = [r.tick_p99_ms for r in runs if r.phase == "baseline"]
    loaded = [r.tick_p99_ms for r in runs if r.phase == "loaded"]
    if base and loaded:
        lines += ["", f"Ratio loaded / baseline of the median tick lateness p99: {np.median(loaded) / np.median(base):.2f}."]
    for ph in [p for p in phases if p != "baseline"]:
        lines += ["", f"Each run, {ph}:", "",
                  "| run | outcome | ticks published / skipped | dropped by agents | tick lateness p99 ms | max ms | longest put ms "
                  "| oldest pose held ms | load (1 min) |", "|---|---|---|---|---|---|---|---|---|"]
        for r in (r for r in runs if r.phase == ph):
            what = r.outcome + (f" ({r.message})" if r.outcome != "completed" and r.message else "")
            lines.append(f"| {r.index + 1} | {what} | {r.published} / {r.skipped} | {r.dropped} | {_fmt(r.tick_p99_ms)} | "
                         f"{_fmt(r.tick_max_ms)} | {_fmt(r.put_max_ms)} | {_fmt(r.pose_age_max_ms, 0)} | {r.load1:.1f} |")
    if "loaded" in cpu:
        share = sorted(cpu["loaded"].items(), key=lambda kv: -kv[1])
        lines += ["", "CPU of each process while the loaded and before runs took turns (% of one core, utime + stime): "
                  + ", ".join(f"{n} {v:.0f}" for n, v in share) + "."]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--phases", default="baseline,loaded,before",
                    help="which phases, in order (default baseline,loaded,before; 'experiment' cycles through BUSY_VARIANTS)")
    ap.add_argument("--busy", type=int, default=2, help="busy loops in the loaded phase (default 2)")
    ap.add_argument("--no-write", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also write every run as JSON here")
    ap.add_argument("--ws-client", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--busy-loop", action="store_true", help=argparse.SUPPRESS)
    if sys.argv[1:2] == ["--stream-diag-child"]:
        return stream_diag_main(sys.argv[2:])
    args, _ = ap.parse_known_args()
    if args.ws_client:
        return ws_client_main(args.ws_client)
    if args.busy_loop:
        return busy_main()
    with tempfile.TemporaryDirectory(prefix="atugv-busy-") as d:
        runs, cpu, info = bench(args.runs, args.busy, Path(d), tuple(args.phases.split(",")))
    if args.json is not None:
        args.json.write_text(json.dumps({"runs": [r.__dict__ for r in runs], "cpu": cpu, "info": info}, indent=1))
    md = render(runs, cpu, args.busy)
    section = "busy-variants" if set(r.phase for r in runs) - set(PHASE_TEXT) else "busy"
    if section == "busy-variants":
        md = md.replace("## The closed loop on a busy ground station (`bench/busy_bench.py`)",
                        "## Busy ground station: which priorities (`bench/busy_bench.py --phases experiment`)", 1) + (
            "\n\nVariants, one run each in turn under the same load: `rt` the class of the simulator, agents, gateway "
            "and stream (`0`/`-10`: the normal class at that niceness, `rr`: every thread in SCHED_RR 10), `obs` the "
            "observers' niceness, `cc` the setpoints' congestion control.")
    print(md)
    if not args.no_write:
        from results_md import update_section

        print(f"wrote section '{section}' of {update_section(section, md)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
