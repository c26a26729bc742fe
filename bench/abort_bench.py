"""Abort latency on the walkthrough's seven-cell rig: acknowledged abort against the old single put.

Real processes: `atugv sim --vehicle seven_cell --scenario door`, four `atugv agent`s and
`atugv gateway --emulate`, joined to a listening hub session that only watches. Each trial
first re-arms everyone (a bare `Arm`, nothing moves), then starts an abort process and
measures, from the moment that process was started, when the last of the five parties (four
agents, the gateway) reported it (the hub's receive time of the first `aborted` agent state /
`estop` gateway status naming the trial's reason), and whether all five did within 3 s:

- ``acknowledged``: `atugv abort --reason R` (runtime/abort.py: repeated until every live
  party echoes its id; the process exits once all confirmed);
- ``single put`` (the baseline, measured in the same run): the earlier `atugv abort`, one put
  as soon as one subscriber matches (this script's ``--single-put`` mode).

Both idle and with two busy loops on the machine's two cores. Writes section ``abort`` of
bench/RESULTS.md. ``python bench/abort_bench.py [--trials N] [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

from results_md import quantile  # the bench folder: this script's own

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

PARTIES = ("agent of cell 1", "agent of cell 2", "agent of cell 3", "agent of cell 4", "servo gateway")


def single_put(reason: str, endpoint: str) -> int:
    """The earlier `atugv abort`: wait for one matching subscriber, put once."""
    import zenoh

    from runtime import keys
    from runtime.abort import new_abort
    from runtime.zenoh_bridge import open_session, peer_settings

    with open_session(peer_settings(connect=[endpoint])) as s:
        pub = s.declare_publisher(keys.CONTROL_ABORT, congestion_control=zenoh.CongestionControl.BLOCK,
                                  priority=zenoh.Priority.REAL_TIME, express=True)
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
        if pub.matching_status.matching:
            matched.set()
        matched.wait(2.0)
        pub.put(new_abort(reason).to_bytes())
        listener.undeclare()
        pub.undeclare()
    return 0


class Heard:
    """First `aborted` report of each party per reason (hub receive time, UNIX s)."""

    def __init__(self, session) -> None:
        from runtime import keys
        from runtime.wire import AgentState, GatewayState, GatewayStatus, Mode

        self.first: dict[str, dict[str, float]] = {}
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)

        def mark(reason: str, who: str) -> None:
            with self.cond:
                self.first.setdefault(reason, {}).setdefault(who, time.time())
                self.cond.notify_all()

        def on_agent(sample) -> None:
            st = AgentState.from_bytes(sample.payload.to_bytes())
            if st.mode is Mode.ABORTED and st.abort_reason:
                mark(st.abort_reason, f"agent of cell {st.cell}")

        def on_gateway(sample) -> None:
            st = GatewayStatus.from_bytes(sample.payload.to_bytes())
            if st.state is GatewayState.ESTOP and st.message.startswith("abort: "):
                mark(st.message[len("abort: "):], "servo gateway")

        self.subs = [session.declare_subscriber(keys.agent_state_key(0).rsplit("/", 1)[0] + "/*", on_agent),
                     session.declare_subscriber(keys.GATEWAY_STATUS, on_gateway)]

    def wait_all(self, reason: str, timeout: float) -> dict[str, float]:
        deadline = time.monotonic() + timeout
        with self.cond:
            while len(self.first.get(reason, {})) < len(PARTIES) and time.monotonic() < deadline:
                self.cond.wait(max(0.0, deadline - time.monotonic()))
            return dict(self.first.get(reason, {}))


def run_condition(endpoint: str, hub, heard: Heard, method: str, trials: int, tag: str) -> list[dict]:
    from runtime import keys
    from runtime.wire import Arm

    out = []
    for i in range(trials):
        hub.put(keys.CONTROL_ARM, Arm(f"{i:016x}", time.time() + 60.0).to_bytes())  # clears the last abort
        time.sleep(0.3)  # let every party arm (a bench pause, not a synchronisation the result depends on)
        reason = f"{tag} {method} {i}"
        argv = ([sys.executable, "-m", "atugv_cli", "abort", "--reason", reason, "--connect", endpoint]
                if method == "acknowledged" else [sys.executable, __file__, "--single-put", reason, "--connect", endpoint])
        t0 = time.time()
        proc = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=60)
        t_exit = time.time()
        got = heard.wait_all(reason, 3.0)
        missed = [p for p in PARTIES if p not in got]
        out.append({"method": method, "trial": i, "rc": proc.returncode, "exit_s": t_exit - t0,
                    "last_s": (max(got.values()) - t0) if got else None, "missed": missed})
    return out


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def summarise(rows: list[dict]) -> dict:
    done = [r["last_s"] for r in rows if not r["missed"] and r["last_s"] is not None]
    return {"n": len(rows), "all_heard": sum(1 for r in rows if not r["missed"]),
            "p50": statistics.median(done) if done else None, "p99": quantile(done, 0.99) if done else None,
            "exit_p50": statistics.median(r["exit_s"] for r in rows),
            "rc": sorted({r["rc"] for r in rows}), "missed": [m for r in rows for m in r["missed"]]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="3 trials per condition, no RESULTS.md")
    ap.add_argument("--single-put", metavar="REASON", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--connect", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.single_put is not None:
        return single_put(args.single_put, args.connect)
    from runtime import keys
    from runtime.demo import SERVO_MAP, Children, Readiness
    from runtime.zenoh_bridge import open_session, peer_settings

    trials = 3 if args.quick else args.trials
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    results: dict[str, dict] = {}
    with ExitStack() as stack:
        hub = stack.enter_context(open_session(peer_settings(listen=[endpoint])))
        children = Children(Path("/tmp/atugv-abort-bench"))
        stack.callback(children.stop, None, 5.0)
        ready = Readiness(hub)
        stack.callback(ready.close)
        conn = ["--connect", endpoint]
        children.spawn("sim", ["sim", "--vehicle", "seven_cell", "--scenario", "door", *conn])
        for c in (1, 2, 3, 4):
            children.spawn(f"agent{c}", ["agent", "--cell", str(c), "--vehicle", "seven_cell", *conn])
        children.spawn("gateway", ["gateway", "--emulate", "--map", str(SERVO_MAP), "--vehicle", "seven_cell", *conn])
        need = {keys.alive_agent_key(c) for c in (1, 2, 3, 4)} | {keys.ALIVE_GATEWAY}
        ready.wait(lambda r: need <= r.alive, 120, children, "agents and gateway")
        time.sleep(3.0)  # the gateway's nodes past their handshake
        heard = Heard(hub)
        for load in ("idle", "2 busy loops"):
            busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2 if load != "idle" else 0)]
            try:
                for method in ("single put", "acknowledged"):
                    load0 = os.getloadavg()[0]
                    rows = run_condition(endpoint, hub, heard, method, trials, load)
                    results[f"{method}, {load}"] = {**summarise(rows), "load": (load0, os.getloadavg()[0])}
                    print(method, load, results[f"{method}, {load}"], flush=True)
            finally:
                for b in busy:
                    b.kill()
                    b.wait()
    if args.quick:
        return 0
    lines = ["## Abort latency (bench/abort_bench.py)", "",
             f"Seven-cell rig, real processes (sim, 4 agents, gateway --emulate); {trials} aborts per row. Time from "
             "starting the abort process to the last of the 5 parties reporting `aborted` (agents) / `estop` (gateway), "
             "over the trials where all 5 did (waiting up to 3 s after the process exited); the process's own exit time. The baseline is the earlier "
             "single put (after one matching subscriber), measured in the same run.", "",
             "'idle' = no busy loops of the bench's own; the machine's load average (1 min, other engineers' work "
             "included) is in the last column.", "",
             "| method, load | all 5 stopped | p50 last report | p99 last report | p50 process exit | exit codes | parties missed | load average |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        p50 = f"{r['p50']:.3f} s" if r["p50"] is not None else "-"
        p99 = f"{r['p99']:.3f} s" if r["p99"] is not None else "-"
        missed = ", ".join(sorted(set(r["missed"]))) or "none"
        lines.append(f"| {name} | {r['all_heard']}/{r['n']} | {p50} | {p99} | {r['exit_p50']:.3f} s | {r['rc']} | "
                     f"{missed} ({len(r['missed'])}) | {r['load'][0]:.1f}–{r['load'][1]:.1f} |")
    from results_md import update_section

    update_section("abort", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
